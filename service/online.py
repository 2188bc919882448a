"""Online refinement: iSAM2 estimates of ``T_lidar_camera`` as motion windows arrive.

    est = OnlineEstimator(params)
    for doc in est.step(buffer.snapshot()):   # call again whenever more data is buffered
        publish(doc)                          # evlcal.estimate/1, one per integrated window

Stages (the batch calibrator's, :mod:`evlcal.service.calibrator`, run incrementally):

1. once the static stage is seen (``static_stage.find_static_interval`` succeeds and at
   least ``motion_lead_s`` of data follows it): the static cloud, edge cloud, registration
   map and the event-window duration, ONCE;
2. each new window (complete when its event window and the LiDAR half window around its
   centre are buffered, plus one window spacing so the rotation track is supported on both
   sides of the scan): contrast maximisation (chained from the previous omega), the
   rotation track grown, the scan deskewed and registered by GICP (chained from the
   previous window's pose);
3. warm-up: after ``warmup_windows`` localised windows that turned about two axes
   (``min_axis_spread_deg``), the hand-eye rotation and the
   rotation pivot (translation) from the motion, the warm-up windows re-localised with it;
   the :class:`~evlcal.factors.graph.IncrementalCalibrationGraph` starts at that extrinsic;
4. every window: associated with the current estimate and added (point-to-edge, GICP pose
   prior, hand-eye, between factors), the last ``reassociate_windows`` windows
   re-associated with ``replace_association`` (the gate shrinks along ``gates_px`` as
   windows accumulate), and one document published.

Frames and units as the calibrator: ``X = T_lidar_camera``, ``L_k = T_lidar0_lidark``,
``R_k = R_cam0_camk``, int64 ns, rad inside, covariance [rot(3) rad, trans(3) m], right
perturbation.  ``latency_s`` in a document is wall time from the :meth:`OnlineEstimator.step`
call whose snapshot first held the window complete to the document being ready.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .calibrator import CalibrateParams, nominal_extrinsic
from .estimation import (WindowState, associate_windows, json_safe, omega_information, pivot_from_motion,
                         rotation_angle_deg)
from .errors import CalibrationError, EvlcalError
from .recording import Recording

__all__ = ["ESTIMATE_SCHEMA", "OnlineParams", "OnlineEstimator"]

ESTIMATE_SCHEMA = "evlcal.estimate/1"
_HALF_NS = 50_000_000  # LiDAR half window around a window centre (as the batch calibrator)


@dataclass
class OnlineParams:
    """Settings of the online estimator (units in the names).

    ``init``: 4x4 start ``T_lidar_camera`` (default the nominal); ``warmup_windows``: localised
    windows before the hand-eye rotation / pivot and the first graph update; ``min_rotated_deg``:
    a window counts for the hand-eye rotation when the camera turned this far since the
    static stage; ``min_axis_spread_deg``: the hand-eye rotation waits until the turned windows'
    rotation vectors span a second axis by this much (second singular value, deg), or
    until ``3 * warmup_windows`` windows are localised; ``reassociate_windows``: recent windows re-associated after each new one;
    ``ok_windows``: windows integrated before the status may be "ok"; after that it is
    "ill_conditioned" when the graph's observability report says so.
    """

    init: list | None = None
    window_spacing_ns: int = 50_000_000
    window_duration_ns: int | None = None
    motion_lead_s: float = 0.3
    warmup_windows: int = 6
    min_rotated_deg: float = 2.0
    min_axis_spread_deg: float = 6.0  # rotation about a second axis before the hand-eye rotation
    reassociate_windows: int = 6
    gates_px: tuple = (12.0, 6.0, 4.0, 3.0)
    gate_every: int = 2  # windows integrated per gate step
    ok_windows: int = 10
    sigma_px: float = 1.0
    hand_eye_sigma_rad: float = 2e-3
    association_m: int = 10
    extra_updates: int = 3
    retry_static_ns: int = 200_000_000  # data time between attempts at the static stage
    max_backlog: int | None = 2  # windows waiting for GICP + graph; older ones are left out (None: keep all)
    wait_track_support: bool = False  # localise a window only once CMax covers its LiDAR half window
    calib: CalibrateParams = field(default_factory=CalibrateParams)  # omega noise model


class OnlineEstimator:
    """Incremental calibration of one rig from its growing buffered recording (see module doc).

    Not thread-safe: one worker thread calls :meth:`step`.  ``stage`` is "waiting_static",
    "warming_up" or "integrating"; ``error`` the last problem (a string) when a step could not
    proceed (the estimator keeps its state and retries with more data).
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
        self.motions: list = []  # converged CMax results, in time order
        self.track = None
        self._next_tk = None  # centre of the next window to run CMax on
        self._omega = None
        self.states: list[WindowState] = []  # localised windows (graph candidates)
        self._pending: list = []  # CMax results not yet localised (waiting for track support)
        self.graph = None
        self.integrated = 0
        self.skipped = 0
        self._tried_at = None
        self.diag: dict = {}

    # ------------------------------------------------------------------ stage 1
    def _prepare(self, rec: Recording) -> bool:
        from .edges import static_edges
        from .event_window import plan_windows
        from .registration import RegistrationConfig, StaticMap, map_points

        lo, hi = rec.time_range()
        try:
            se = static_edges(rec)
        except EvlcalError as exc:
            self.error = f"static stage not found yet: {exc}"
            return False
        if se.interval.t1_ns + self.p.motion_lead_s * 1e9 > hi:
            self.error = "static stage seen, waiting for the motion to start"
            return False
        edges = se.result.edges
        if len(edges) < 50:
            raise CalibrationError(f"only {len(edges)} edge points in the static cloud; the scene has too few edges")
        self.static, self.edges = se, edges
        self.smap = StaticMap(se.cloud.xyz, RegistrationConfig())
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
    def _cmax_new(self, rec: Recording, end_ns: int) -> None:
        """CMax on every window whose events and LiDAR half window are buffered."""
        from .cmax import ContrastMaximizer

        if not hasattr(self, "_cm"):
            self._cm = ContrastMaximizer(rec.camera)
        half = self.duration_ns // 2
        need = max(half, _HALF_NS)
        while self._next_tk + need <= end_ns:
            t_k = int(self._next_tk)
            t0, t1 = t_k - half, t_k - half + self.duration_ns
            self._next_tk += self.p.window_spacing_ns
            ev = rec.events(t0, t1)
            if len(ev) < 100:
                self._omega = None
                continue
            res = self._cm.solve(ev, t_k, self._omega, t0=t0, t1=t1, with_edges=True)
            if res.converged and np.all(np.isfinite(res.omega)):
                self._omega = res.omega
                self.motions.append(res)
                self._pending.append(res)
            else:
                self._omega = None

    def _grow_track(self) -> None:
        from .registration import RotationTrack

        times = np.array([m.t_k for m in self.motions], np.int64)
        self.track = RotationTrack(times, np.array([m.omega for m in self.motions]))

    def _localise_pending(self, rec: Recording, final: bool) -> list[WindowState]:
        """Localise the pending windows that the track supports past their LiDAR half window."""
        from .registration import _conjugate, localise_window

        out = []
        last_t = int(self.motions[-1].t_k) if self.motions else None
        # behind the data: only the newest windows go to the graph (CMax still ran on every
        # window - the rotation track stays dense, so the GICP chaining is unaffected); never
        # during the warm-up, which needs the windows since the static stage
        if self.p.max_backlog is not None and self.stage == "integrating" and len(self._pending) > self.p.max_backlog:
            n = len(self._pending) - int(self.p.max_backlog)
            del self._pending[:n]
            self.skipped += n
        while self._pending:
            mo = self._pending[0]
            if self.p.wait_track_support and not final and (last_t is None or last_t < mo.t_k + _HALF_NS):
                break
            self._pending.pop(0)
            t_k = int(mo.t_k)
            R = self.track.relative(self.m0, np.array([t_k]))[0]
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
            out.append(st)
        return out

    # ------------------------------------------------------------------ stage 3
    def _warm_up(self, rec: Recording) -> bool:
        from evlcal.factors.graph import GraphOptions, IncrementalCalibrationGraph
        from evlcal.factors.rotation import hand_eye_rotation
        from .registration import localise_windows

        ok = [s for s in self.states if s.pose.ok]
        if len(ok) < self.p.warmup_windows:
            return False
        turned = [s for s in ok if rotation_angle_deg(s.R_cam) > self.p.min_rotated_deg]
        if len(turned) < 3:
            self.error = f"warming up: only {len(turned)} windows turned > {self.p.min_rotated_deg} deg"
            return False
        # the hand-eye rotation needs rotations about two axes at least: the second singular
        # value of the stacked camera rotation vectors (rad) measures the second axis
        from .registration import _so3_log

        sv = np.linalg.svd(np.array([_so3_log(s.R_cam) for s in turned]), compute_uv=False)
        spread = float(np.degrees(sv[1])) if sv.size > 1 else 0.0
        self.diag["warmup_axis_spread_deg"] = spread
        if spread < self.p.min_axis_spread_deg and len(ok) < 3 * self.p.warmup_windows:
            self.error = (f"warming up: the camera turned about one axis only so far (second axis "
                          f"{spread:.2f} deg < {self.p.min_axis_spread_deg} deg)")
            return False
        X = self.X0.copy()
        try:
            X[:3, :3] = hand_eye_rotation(np.array([s.L[:3, :3] for s in turned]), np.array([s.R_cam for s in turned]))
        except (EvlcalError, ValueError) as exc:
            self.error = f"warming up: hand-eye rotation not determined yet ({exc})"
            return False
        self.diag["motion_rotation"] = {"pairs": len(turned), "moved_deg": rotation_angle_deg(self.X0[:3, :3].T @ X[:3, :3])}
        poses = localise_windows(rec, self.smap, [s.t_k for s in self.states], _HALF_NS, self.track, X,
                                 t_static_end=self.m0)
        for s, pose in zip(self.states, poses):
            s.pose, s.L = pose, pose.T_lidar0_lidark.copy()
        c = pivot_from_motion(self.states)
        if c is not None and self.p.init is None:
            X[:3, 3] = c
            self.diag["motion_translation"] = {"pivot_lidar_m": c.tolist()}
        self.X = X
        opts = GraphOptions(sigma_px=self.p.sigma_px, hand_eye_sigma_rad=self.p.hand_eye_sigma_rad)
        self.graph = IncrementalCalibrationGraph(self.cam.K, X, opts, extra_updates=self.p.extra_updates)
        self.stage = "integrating"
        return True

    # ------------------------------------------------------------------ stage 4
    def _gate(self) -> float:
        g = self.p.gates_px
        return float(g[min(self.integrated // max(1, self.p.gate_every), len(g) - 1)])

    def _associate(self, states: list) -> dict:
        return associate_windows(states, self.edges, self.occ, self.cam.K, self.cam, self.X, self._gate(),
                              self.p.association_m, use_holdout=False)

    def _integrate(self, s: WindowState) -> bool:
        """Add window ``s`` to the graph, re-associate the recent windows, update the estimate."""
        from evlcal.factors.graph import Window

        if not s.pose.ok:
            return False
        a = self._associate([s]).get(s.k)
        if a is None or len(a) < 10:
            pts, c, n = np.empty((0, 3)), np.empty((0, 2)), np.empty((0, 2))
        else:
            pts, c, n = s.edge_positions[a.index], a.c, a.n
        self.graph.add_window(Window(index=s.k, t_ns=s.t_k, points=pts, centroids=c, normals=n, lidar_pose=s.L,
                                     lidar_information=s.pose.information, omega=s.motion.omega,
                                     omega_information=omega_information(s.motion, self.p.calib.omega_abs_sigma, self.p.calib.omega_rel_sigma),
                                     camera_rotation=s.R_cam))
        self.integrated += 1
        self.X = self.graph.estimate()
        recent = [w for w in self.states if w.k in self.graph.windows and w.k != s.k][-self.p.reassociate_windows:]
        assoc = self._associate(recent)
        extra, self.graph.extra_updates = self.graph.extra_updates, 0  # relinearise once after all swaps
        try:
            self._reassociate(recent, assoc)
        finally:
            self.graph.extra_updates = extra
        if recent:
            self.graph.update(extra)
        self.X = self.graph.estimate()
        return True

    def _reassociate(self, recent: list, assoc: dict) -> None:
        for w in recent:
            a = assoc.get(w.k)
            if a is None or len(a) < 10:
                self.graph.replace_association(w.k, np.empty((0, 3)), np.empty((0, 2)), np.empty((0, 2)))
            else:
                self.graph.replace_association(w.k, w.edge_positions[a.index], a.c, a.n)

    def _document(self, s: WindowState, t_seen: float) -> dict:
        import gtsam

        marg = np.asarray(self.graph.covariance(), np.float64)
        marg = 0.5 * (marg + marg.T)
        # plus the batch calibrator's floor for systematic error no window statistics can see
        c = self.p.calib
        cov = marg + np.diag(np.concatenate([np.full(3, np.radians(c.systematic_floor_deg) ** 2),
                                             np.full(3, c.systematic_floor_m ** 2)]))
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        ppre, ill, weak = None, False, []
        try:
            sol = self.graph.solution()
            ppre = float(sol.reprojection.ppre_px)
            ill = bool(sol.observability.ill_conditioned)
            weak = sol.observability.to_dict().get("weak_directions", [])
        except (EvlcalError, ValueError, AttributeError):  # no edge rows yet
            pass
        if self.integrated < self.p.ok_windows:
            status = "warming_up"
        elif ill:
            status = "ill_conditioned"
        else:
            status = "ok"
        q = gtsam.Rot3(self.X[:3, :3]).toQuaternion()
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
            "t_ns": int(s.t_k + _HALF_NS),
            "t_window_ns": int(s.t_k),
            "gate_px": self._gate(),
            "ppre_px": ppre,
            "status": status,
            "weak_directions": weak,
            "latency_s": time.monotonic() - t_seen,
            "published_unix_s": time.time(),
        })

    # ------------------------------------------------------------------ driver
    def step(self, rec: Recording, *, final: bool = False) -> list[dict]:
        """Advance with the buffered ``rec`` (a snapshot); returns the new estimate documents.
        ``final``: no more data will come (localise the windows still waiting for track support)."""
        t_seen = time.monotonic()
        self.cam = rec.camera
        if self.cam is None:
            self.error = "no camera_info yet"
            return []
        if self.stage == "waiting_static":
            hi = int(rec.time_range()[1]) if (rec.event_count or rec.scan_count) else None
            if hi is None or (self._tried_at is not None and hi - self._tried_at < self.p.retry_static_ns):
                return []
            self._tried_at = hi
            if not self._prepare(rec):
                return []
        end = self._data_end(rec)
        self._cmax_new(rec, end)
        if not self.motions:
            return []
        self._grow_track()
        new = self._localise_pending(rec, final)
        docs = []
        if self.stage == "warming_up":
            if not self._warm_up(rec):
                return []
            new = list(self.states)  # integrate everything seen during warm-up
        for s in new:
            try:
                if self._integrate(s):
                    docs.append(self._document(s, t_seen))
                    self.error = ""
            except EvlcalError as exc:
                self.error = f"window {s.k}: {exc}"
            except ValueError as exc:  # FactorInputError
                self.error = f"window {s.k}: {exc}"
        return docs

    @staticmethod
    def _data_end(rec: Recording) -> int:
        """Latest time both streams have reached (ns): min(last event, last LiDAR point)."""
        st = rec.scan_table
        lidar_end = int(np.max(st.t_max)) if len(st.t_max) else int(rec.time_range()[0])
        eb = rec._event_time_bounds()
        ev_end = int(eb[1]) if eb else int(rec.time_range()[0])
        return min(lidar_end, ev_end)
