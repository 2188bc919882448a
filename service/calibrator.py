"""The calibration engine: runs the stages and owns the outer association loop.

    result = calibrate(recording, CalibrateParams(...), progress=callback)
    result.to_dict()  # the result document (docs/result-schema.md)

Stages (paper III-B..E, plus the joint graph):

1. static stage: the stationary interval, the static cloud P_s, the edge cloud P_e;
2. motion stage: event windows, contrast maximisation per window (omega_k, sharp
   image, edge event pixels), a rotation track from the omegas;
3. LiDAR localisation: every window's scan deskewed along the rotation track with the
   current extrinsic and registered to P_s by GICP (pose L_k + information); with the
   motion rotation (default) this first pass is rough (one wide-gate VGICP pass, 15 cm
   scan voxels; GICP on 10 cm for the paper's pipeline, which keeps these poses): it only feeds
   step 4, the pivot and the first outer rounds;
4. rotation first, from the motion: hand-eye rotation between the GICP and the CMax
   rotations (closed form);
5. outer loop: associate edge points to event edges (12 px gate, then 3 px), solve the
   factor graph (point-to-edge, GICP pose priors, hand-eye, rotation between factors;
   staged rotation -> translation -> all in the first round), redo deskew/GICP after
   the first ``rough_rounds`` (2) rounds (from the current poses, narrow gate only;
   earlier if the extrinsic moved > 5 deg / 10 cm) and whenever the extrinsic moved more
   than a threshold; once X has settled at the narrow gate the event lag and the dark-side
   offset (:mod:`.event_lag`, :mod:`.event_polarity`) are graph variables too; stop when the
   extrinsic and they stop moving (a round moving it < 0.02 deg / 2 mm, them < 0.02 px); a
   second start (the motion pivot, or the given start) runs only when the first is doubtful
   (held-out PPRE above ``doubt_holdout_ppre_px``, 0.41 px), ran out of rounds still moving,
   or failed; while
   the best is still doubtful, up to ``doubt_restarts`` (2) restarts from it, every window
   deskewed and registered afresh (the x-rotation / y-translation valley);
6. held-out windows decide: a refinement whose held-out cost is worse than its start
   (both scored on the final LiDAR poses) is not returned;
7. covariance (:mod:`~evlcal.service.covariance`): the window-clustered sandwich estimate
   scaled by 3 (sd), never smaller than the graph's marginal, plus a small floor;
   observability report.

Frames: ``X = T_lidar_camera``; ``L_k = T_lidar0_lidark``; ``R_k = R_cam0_camk``;
omega in the camera body frame.  All times int64 ns.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import numpy as np

from .event_lag import offset_design, separable_offsets
from .event_polarity import edge_polarity
from .estimation import (WindowState, associate_windows, json_safe, omega_information, pivot_from_motion,
                         rotation_angle_deg)
from .association import EventIndex
from .errors import CalibrationError, EvlcalError
from .covariance import extrinsic_covariance
from .motion_stage import finish_motion_stage, start_motion_stage
from .parallel import single_threaded_blas
from .recording import Recording

__all__ = ["CalibrateParams", "CalibrationResult", "Prepared", "prepare", "calibrate", "service_engine", "PARAMETERS", "nominal_extrinsic",
           "RESULT_SCHEMA"]

RESULT_SCHEMA = "evlcal.result/1"

ProgressFn = Callable[[float, str], None]


def nominal_extrinsic() -> np.ndarray:
    """The paper's nominal ``T_lidar_camera``: camera looking along LiDAR +x, zero translation
    (camera z = LiDAR x, camera x = -LiDAR y, camera y = -LiDAR z)."""
    X = np.eye(4)
    X[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return X


@dataclass
class CalibrateParams:
    """Parameters of one calibration (all optional).  Units in the names.

    ``init``: 4x4 ``T_lidar_camera`` start (default: :func:`nominal_extrinsic`).
    ``static_interval_ns`` / ``motion_interval_ns``: overrides of the detection.
    ``window_spacing_ns``: between event-window centres; ``max_windows``: at most this
    many windows in the graph (evenly thinned; contrast maximisation runs on all of them for
    the rotation track; 40 instead of 60 was measured 0.13 deg / 0.5 cm off instead of 0.06 /
    0.2 on the office 3 s + 4 s); ``cmax_max_events``: events per window used by contrast
    maximisation (time-uniform stride; 50 k instead of all ~100 k: 0.11 deg / 0.7 cm there).  ``holdout_every``: every n-th window is held out of
    the fit and scores it (0 = none).  ``gates_px``: association gate per outer round.
    ``motion_rotation``: use the hand-eye rotation from the motion as the start.
    ``motion_translation``: also try the rotation pivot seen in the GICP poses as the
    translation start (the camera centre for rotation centred on the camera).
    ``joint``: the full graph (GICP priors with L_k free, hand-eye and between factors);
    False = the paper's pipeline (edge factors only, L_k fixed from GICP, no re-deskew): the
    L_k are then those of the first localisation pass, deskewed with the start extrinsic -
    with ``motion_rotation`` the rough pass (one wide-gate GICP pass on 10 cm voxels); the
    starts (motion rotation, pivot) and the outer loop are the same.  Measured on seeds 0-3
    of office and lab, 1 s + 1.5 s and 3 s + 4 s (benchmarks/RESULTS.md): the joint graph was the
    more accurate in 7 of 16 in rotation and 6 of 16 in translation - neither is reliably better;
    the motion factors carry 0.2-3.4 % of the edges' information on the rotation of X.
    ``starts``: at most this many starts (the given/nominal one and the motion pivot);
    a further start runs only while the best so far is doubtful: its held-out PPRE above
    ``doubt_holdout_ppre_px`` (the x-rotation / y-translation trade-off of large initial
    errors shows as a larger residual spread), its outer loop ran out of rounds without
    converging, or it failed.  ``doubt_restarts``: when the
    best of those is still doubtful, at most this many further starts from the best
    estimate itself (scans deskewed and registered afresh with it, the event lag started at
    its estimate); the lowest held-out cost wins, and ``diagnostics.doubtful`` says when the
    winner is still above the threshold (its status is then ``ill_conditioned`` at best).
    ``gates_px``: the first round's gate (widened up to 4x when it finds no edges), then
    the later rounds'; the last one repeats.  Gates (6, 4, 3, 3) after the first were measured
    to pull both starts 0.2 deg / 1.5 cm away before slowly coming back (office 3 s + 4 s); going
    straight from 12 to 3 px left the lab 3 s + 4 s (seed 0) oscillating 0.3 deg per round and
    1.5 deg off in the end, so the default is 12, 6, 3 px (that lab run 0.06 deg / 0.4 cm, the
    office one 0.09 deg / 0.3 cm).  ``converge_deg``/``converge_m``:
    the outer loop stops once a round at the last gate, with no re-deskew, moved X less
    (and the event lag less than ``converge_lag_px``).
    ``event_lag_px``: how far event edges trail the intensity edges along the image motion
    (:mod:`.event_lag`), the start value; ``estimate_event_lag``: a variable of the graph
    (``factors.graph.EDGE_OFFSET_KEY``, estimated with X) from the first round at a gate of at
    most ``lag_gate_px`` that moved X less than ``lag_settled_deg`` / ``lag_settled_m`` (that
    round is solved again with it), where the motion sweeps the edges both ways
    (:func:`.event_lag.separable_offsets`); simulator: 0.20-0.42 px estimated where the truth
    measures 0.35-0.39.
    ``estimate_dark_side``: with the lag, the events' dark-side offset (:mod:`.event_polarity`:
    event edges sit 0.1-0.3 px towards the dark side of the intensity edges; the edge pixels'
    polarity tells which side is dark), in the joint graph only (``joint=False`` is the
    paper's pipeline); it needs the windows' association to carry their pixels' polarity and
    the offset (``_AssociationShare.dark_px``), without which the lag is estimated alone.  It
    becomes a variable with the lag, and only where the settled round's solution without it would
    be ``ok`` (X well determined without it): estimated regardless, lab seed 2 (1 s + 1.5 s) went
    from 0.25 deg / 2.2 cm ``ill_conditioned`` to 0.34 deg / 3.2 cm ``ok`` (the offset, -0.2 px
    where the truth says -0.03, soaked up the misfit of a wrong X).  As graph variables (instead of
    alternating steps between the rounds, 2-4 rounds more) the two are part of X's covariance;
    measured over 12 Avia recordings (RESULTS, "Eleventh session"): 3 s + 4 s median 0.060 deg /
    0.27 cm -> 0.057 / 0.22, 1 s + 1.5 s 0.092 / 0.86 -> 0.092 / 0.74, 5-9 rounds instead of 7-11.
    ``max_std_rotation_deg`` / ``max_std_translation_m``: the accuracy the calibration is
    for; a direction whose 1-sigma (statistics plus the systematic floor) exceeds it makes
    the status ``ill_conditioned`` and is named in ``status_reason``.
    """

    init: list | None = None
    static_interval_ns: list | None = None
    motion_interval_ns: list | None = None
    window_spacing_ns: int = 50_000_000
    window_duration_ns: int | None = None  # None: chosen from the event rate (event_window.plan_windows)
    max_windows: int = 60
    cmax_max_events: int = 400_000  # contrast maximisation uses at most this many events per window (time-uniform stride)
    # ... and fits omega on at most this many (the sharp image and its edges from cmax_max_events):
    # 30 k of the ~60 k of a 50 ms window took CMax from 6.3 to 2.7 s CPU (81 windows; median omega error
    # 1.34 -> 1.41 %) but sent office seed 0 (3 s + 4 s) into the second minimum (0.255 deg / 2.5 cm; 0.075 /
    # 0.13 with all events), so all by default
    cmax_fit_events: int = 400_000
    holdout_every: int = 5
    gates_px: tuple = (12.0, 6.0, 3.0)
    max_rounds: int = 8
    motion_rotation: bool = True
    motion_translation: bool = True
    joint: bool = True
    redeskew_deg: float = 0.2
    redeskew_m: float = 0.02
    # the first rough_rounds rounds run on the rough first-pass poses (deskewed with the start; unless X
    # has moved from it more than rough_keep_*): 2 instead of 1 saves one deskew/GICP pass of every
    # window (3 -> 2 passes on office and lab seeds 0-1, 3 s + 4 s, from the nominal, whose rough poses
    # are deskewed 2.5-3 deg / 5 cm off; errors within 0.01 deg / 0.2 mm of 1's)
    rough_rounds: int = 2
    rough_keep_deg: float = 5.0
    rough_keep_m: float = 0.1
    # rounds at the 3 px gate jitter by 0.010-0.015 deg / 0.7-1.3 mm (re-association; office
    # 3 s + 4 s), and move by a third of the previous move before that: 0.02 deg / 2 mm leaves
    # < 0.01 deg / 1 mm, a tenth / a quarter of the systematic floor below
    converge_deg: float = 0.02
    converge_m: float = 0.002
    starts: int = 3
    # converged runs score 0.29-0.41 px held out with the event lag (0.43-0.58 without); the 3 deg /
    # 0.2 m protocol's 4 trials in a second minimum (0.22-0.30 deg / 2.4-3.1 cm off) scored 0.50-0.59.
    # With the dark-side offset converged runs score 0.27-0.39 (the tests' 1 s + 1.5 s recordings,
    # 3 s + 4 s office/lab), and valley ends of the 10 deg / 0.5 m protocol 0.427-0.45 (0.20-0.23 deg /
    # 1.9-2.2 cm off, `ok`): 0.45 let them through, 0.41 restarts them (all four then within 0.11 deg /
    # 0.7 cm; benchmarks/RESULTS.md, session 6 final)
    doubt_holdout_ppre_px: float = 0.41
    # restarts from the best estimate while it is still doubtful (_restarts_while_doubtful)
    doubt_restarts: int = 2
    association_m: int = 10
    event_lag_px: float = 0.0  # event edges trail intensity edges along the flow (association.associate): the start
    estimate_event_lag: bool = True  # ... a graph variable (_solve_round) once the gate is
    lag_gate_px: float = 4.0  # at most this
    converge_lag_px: float = 0.02  # the loop stops when the lag (and dark offset) also move less than this
    lag_settled_deg: float = 0.1  # ... and from a round that moved X less than this
    lag_settled_m: float = 0.005
    # ... and with it the dark-side offset (event_polarity), joint only, where the settled round's
    # solution without it is `ok` (_offset_columns): improves the medians on both lengths (RESULTS)
    estimate_dark_side: bool = True
    min_edge_linearity: float = 0.0  # keep edge points whose local PCA is at least this line-like
    sigma_px: float = 1.0
    hand_eye_sigma_rad: float = 2e-3  # per window: how strongly the motion ties the extrinsic rotation
    omega_rel_sigma: float = 0.02  # angular-velocity noise, relative (measured on the simulator)
    omega_abs_sigma: float = 0.02  # rad/s floor
    # a floor added to every axis of X's covariance (service/covariance.py), on top of the
    # two-way (windows x edge cells) clustered estimate times covariance.CLUSTERED_INFLATION (1.8,
    # fitted against the truth on 1 s + 1.5 s and 3 s + 4 s recordings): what the outer loop does
    # not resolve (it stops at moves < 0.02 deg / 2 mm; rounds jitter by
    # 0.01-0.015 deg / 0.7-1.3 mm).  It was 0.1 deg / 4 mm with no inflation: that floor was the whole
    # covariance (mean NEES 1.8 on 3 s + 4 s recordings, 4.0 on 1 s + 1.5 s)
    systematic_floor_deg: float = 0.02
    systematic_floor_m: float = 0.001
    # converged simulator runs: 0.43-0.58 px at the final 3 px gate; associations at random
    # inside that gate score ~0.75 px and more, so a result above this is not trusted
    max_holdout_ppre_px: float = 0.75
    # status ill_conditioned when some direction's 1-sigma exceeds these: the accuracy asked for
    max_std_rotation_deg: float = 0.2
    max_std_translation_m: float = 0.01
    # a re-deskew after an earlier one starts each window's GICP from its last GICP pose, not from the
    # graph's pose (fewer iterations; see _localise)
    refine_from_gicp: bool = True
    # a re-deskew after a refined one, X having moved at most this since the last, carries each GICP
    # pose to the new deskew to first order (registration.shift_for_deskew, ~5 ms per window) instead
    # of a new GICP (~75 ms per window; see RESULTS, fifth speed pass); 0 = always GICP
    redeskew_linear_deg: float = 1.0
    redeskew_linear_m: float = 0.05
    # the narrow-gate (refine) registration: "VGICP" against the map's 5 cm Gaussian voxels, or "GICP"
    # against its points (registration.RegistrationConfig.refine_registration_type), on scans
    # downsampled to refine_scan_voxel_m (the rough pass: registration_wide).  Office 3 s + 4 s, 60
    # windows refined at the true extrinsic: GICP on 5 cm scans 0.034 deg / 2.7 mm off the truth (median),
    # pose NEES 10.6, 88 ms CPU per window; VGICP on 5 cm 0.024 / 2.0, NEES 6.9, 80 ms; VGICP on 7 cm
    # 0.026 / 2.2, NEES 7.4, 59 ms (GICP on 7 cm had moved the poses up to 0.069 deg / 6.3 mm, NEES 11.9).
    # bench_accuracy office/lab 0-1: median 0.069 / 0.44 cm (GICP 5 cm), 0.070 / 0.48 (VGICP 5 cm),
    # 0.072 / 0.49 (VGICP 7 cm); worst 0.090 / 0.76, 0.090 / 0.69, 0.086 / 0.71
    registration_refine: str = "VGICP"
    refine_scan_voxel_m: float = 0.07
    # the wide-gate pass (the rough first localisation, and the chained windows of a full pass) of the
    # joint graph: "VGICP" against 0.3 m Gaussian voxels of the map, or "GICP" (the paper's pipeline,
    # joint=false, keeps GICP: its L_k are these poses).  Office 3 s + 4 s, 60 windows, 15 cm scan
    # voxels, at the true extrinsic: GICP 0.056 deg / 6.0 mm off the truth (median), 59 of 60 ok, 14 ms
    # CPU per window in the registration itself (35 ms in all); VGICP 0.035 / 3.8, 60 of 60, 2 ms (23)
    registration_wide: str = "VGICP"
    seed: int = 0
    workers: int = 2  # processes (this one + helpers, service/parallel.py) for CMax and deskew/GICP (same result as 1)

    @classmethod
    def from_dict(cls, d: dict | None) -> "CalibrateParams":
        """Build from a JSON-like dict; unknown or ill-typed keys raise CalibrationError naming them."""
        d = dict(d or {})
        names = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(d) - names)
        if unknown:
            raise CalibrationError(f"unknown calibration parameter(s) {unknown}; known: {sorted(names)}")
        out = cls()
        for k, v in d.items():
            default = getattr(out, k)
            if v is None:
                setattr(out, k, None)
                continue
            if default is None and k == "window_duration_ns":
                default = 0
            try:
                if default is None:  # list-valued (init, intervals): checked where used
                    v = list(np.asarray(v, np.float64).ravel()) if k == "init" else [int(x) for x in v]
                elif isinstance(default, bool):
                    if not isinstance(v, bool):
                        raise TypeError
                elif isinstance(default, int) and not isinstance(default, bool):
                    if isinstance(v, bool) or int(v) != v:
                        raise TypeError
                    v = int(v)
                elif isinstance(default, float):
                    if isinstance(v, bool):
                        raise TypeError
                    v = float(v)
                elif isinstance(default, tuple):
                    v = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise CalibrationError(f"calibration parameter {k!r} = {v!r} has the wrong type "
                                       f"(expected {type(default).__name__})") from None
            setattr(out, k, v)
        return out

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass
class CalibrationResult:
    """The outcome.  ``document`` is the JSON result (schema :data:`RESULT_SCHEMA`); the
    other fields keep arrays for reports (sharp images, edge cloud, windows)."""

    document: dict
    T_lidar_camera: np.ndarray
    covariance: np.ndarray
    status: str
    report_data: dict = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict:
        return self.document


# --------------------------------------------------------------------------- helpers

def _delta(X_a: np.ndarray, X_b: np.ndarray) -> tuple[float, float]:
    D = np.linalg.inv(X_a) @ X_b
    return rotation_angle_deg(D[:3, :3]), float(np.linalg.norm(D[:3, 3]))


class _Progress:
    def __init__(self, fn: ProgressFn | None):
        self.fn = fn

    def __call__(self, fraction: float, message: str) -> None:
        if self.fn is not None:
            self.fn(float(min(1.0, max(0.0, fraction))), message)


# --------------------------------------------------------------------------- stages

# scan voxels of the first, rough localisation pass.  The joint graph only starts from its poses (the
# hand-eye rotation, the pivot, the first rough_rounds rounds; then every window is refined at full
# resolution): 15 cm instead of 10 took that pass from 2.9-3.4 to 2.1-2.3 s CPU (office 3 s + 4 s, 60
# windows), its poses 0.104 deg / 7.7 mm off the truth (median) instead of 0.100 / 7.0, 59 of 60 ok
# instead of 60, and bench_accuracy's four 3 s + 4 s recordings ended 0.071 deg / 0.43 cm (median)
# instead of 0.069 / 0.44.  The paper's pipeline (joint=False) keeps these poses as its L_k: 10 cm.
# With the VGICP wide pass (registration_wide): 20 cm instead of 15 took it from 1.26 to 1.02 s CPU (60 windows,
# one process), 60 of 60 ok either way, poses 0.083 deg / 5.2 mm off the truth (median) instead of 0.077 / 4.3
# from the nominal; bench_accuracy office/lab 0-1 median 0.070 deg / 0.49 cm either way, worst 0.083 / 0.63
# instead of 0.082 / 0.62 (benchmarks/RESULTS.md, issue 7 sixth pass)
_ROUGH_VOXEL_M = 0.2
_ROUGH_VOXEL_FIXED_M = 0.1


_CHAINS = 2  # the first pass chains the windows in two independent runs (one per core)


def _localise(rec, smap, states, track, X, half_ns, t_static_end, redo_all=True, passes="all",
              passes_initial="refine", scan_voxel_m=None, workers=None, from_gicp=False, shift_from=None):
    """Deskew + GICP of every window (:func:`registration.localise_windows`): with
    ``redo_all`` chained, in two runs (each started from the rotation track) that a helper
    process can share; ``redo_all=False`` starts the windows that are already localised from
    their estimates, with the GICP passes ``passes_initial`` ("refine": only the narrow gate,
    the start being a converged pose of the window); ``passes`` for the others.  The estimate
    is the graph's pose ``L`` or, with ``from_gicp``, the window's last GICP pose (when that was
    a full-resolution narrow-gate one: it lies nearer the new GICP optimum than the graph's pose,
    which the other factors pulled away: office 3 s + 4 s, 2.1 instead of 5.3 GICP iterations per
    window, the poses within 0.002 deg / 0.13 mm (median) of those from the graph's pose).
    ``workers``: processes (this one and helpers; None: up to 2, the cores of the target
    machine); the poses do not depend on it.  ``shift_from``: the extrinsic the windows' current
    GICP poses were deskewed with; each pose is then carried to the deskew with ``X`` to first
    order (:func:`registration.shift_for_deskew`, here, ~5 ms per window) instead of being
    registered again."""
    import os

    from .registration import localise_windows, shift_for_deskew

    if shift_from is not None:
        idx = [i for i, s in enumerate(states) if s.pose is not None and s.pose.ok]
        shifted = shift_for_deskew(rec, smap, [states[i].pose for i in idx], half_ns, track, shift_from, X,
                                   workers=min(2, os.cpu_count() or 1) if workers is None else workers)
        for i, pose in zip(idx, shifted):
            states[i].pose = pose
            states[i].L = pose.T_lidar0_lidark.copy()
        return

    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    initial = None
    if not redo_all:
        initial = [(s.pose.T_lidar0_lidark if from_gicp else s.L)
                   if (s.L is not None and s.pose is not None and s.pose.ok) else None for s in states]
    poses = localise_windows(rec, smap, [s.t_k for s in states], half_ns, track, X, t_static_end=t_static_end,
                             initial=initial, passes=passes, passes_initial=passes_initial, scan_voxel_m=scan_voxel_m,
                             workers=workers, chains=_CHAINS if redo_all else 1)
    for s, pose in zip(states, poses):
        s.pose = pose
        s.L = pose.T_lidar0_lidark.copy()


class _AssociationShare:
    """The point-to-edge association of a round (:func:`estimation.associate_windows`), its
    windows shared with the helper process (:mod:`.parallel`): the outer rounds are otherwise
    serial here while the helper idles (association is ~40 % of a round).  The helper gets the
    edge cloud, the occluders and every window's edge event pixels and angular velocity once
    (per calibration); a round sends it X, the gate, the lag and the poses of its windows.
    The associations are those of :func:`associate_windows` (the same code on the same inputs),
    in window order, wherever they ran; without a helper (or with ``workers`` 1) all run here."""

    _CHUNK = 4  # windows per task: the helper takes tasks from the front, this process from the back

    def __init__(self, states, edges, occluders, K, cam, workers: int):
        self.edges, self.occ, self.K, self.cam = edges, occluders, K, cam
        self.workers = max(1, int(workers))
        self._states = {s.k: s for s in states}
        self._key = None
        self.dark_px = 0.0  # the dark-side offset the associations apply (set by the outer loop)

    def _send(self) -> bool:
        import uuid

        from . import parallel

        if self._key is not None:
            return True
        exs = parallel.helpers(self.workers - 1)
        if not exs:
            return False
        key = uuid.uuid4().hex
        windows = {k: (np.asarray(s.edge_px, np.float64), np.asarray(s.motion.omega, np.float64),
                       None if s.event_index is None else s.event_index.polarity)
                   for k, s in self._states.items()}
        payload = (np.asarray(self.edges.positions, np.float64),
                   None if self.edges.direction is None else np.asarray(self.edges.direction, np.float64),
                   np.asarray(self.occ, np.float64), np.asarray(self.K, np.float64), int(self.cam.width),
                   int(self.cam.height), windows)
        if parallel.submit(exs[0], _remote_association_context, key, payload) is None:
            return False
        self._key = key
        return True

    def __call__(self, states, X, gate, m, use_holdout, lag_px=0.0) -> dict:
        from . import parallel

        eligible = [s for s in states
                    if s.holdout == use_holdout and s.L is not None and not (s.pose is not None and not s.pose.ok)]
        if self.workers <= 1 or len(eligible) <= self._CHUNK or any(s.k not in self._states for s in eligible) \
                or not self._send():
            return associate_windows(states, self.edges, self.occ, self.K, self.cam, X, gate, m,
                                     use_holdout=use_holdout, lag_px=lag_px, dark_px=self.dark_px)
        by_k = {s.k: s for s in eligible}
        X = np.asarray(X, np.float64)
        tasks = [([(s.k, np.asarray(s.L, np.float64)) for s in eligible[i:i + self._CHUNK]], X, float(gate), int(m),
                  bool(use_holdout), float(lag_px), float(self.dark_px)) for i in range(0, len(eligible), self._CHUNK)]

        def local(task):
            wins, X_, gate_, m_, hold_, lag_, dark_ = task
            return associate_windows([by_k[k] for k, _L in wins], self.edges, self.occ, self.K, self.cam, X_, gate_,
                                     m_, use_holdout=hold_, lag_px=lag_, dark_px=dark_)

        parts = parallel.run_split(tasks, local, _RemoteAssociation(self._key), self.workers)
        out = {}
        for part in parts:
            out.update(part)
        return out


class _Lite:
    """The few fields of a window state / pose / camera / edge cloud that association reads."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _remote_association_context(key, payload) -> None:
    from .parallel import helper_state

    positions, direction, occ, K, width, height, windows = payload
    states = {}
    for k, (edge_px, omega, polarity) in windows.items():
        st = WindowState(k, 0, _Lite(omega=omega), edge_px, np.eye(3))
        st.pose = _Lite(ok=True)
        st.event_index = EventIndex(edge_px, polarity)
        states[k] = st
    helper_state()["association"] = (key, _Lite(edges=_Lite(positions=positions, direction=direction), occ=occ, K=K,
                                                cam=_Lite(width=width, height=height), states=states))


class _RemoteAssociation:
    def __init__(self, key):
        self.key = key

    def __call__(self, task) -> dict:
        from .parallel import HelperLost, helper_state

        k_, ctx = helper_state().get("association", (None, None))
        if k_ != self.key:
            raise HelperLost("the helper process lacks the association context")  # the caller computes it
        wins, X, gate, m, hold, lag, dark = task
        sts = []
        for k, L in wins:
            st = ctx.states[k]
            st.L, st.holdout = L, hold
            sts.append(st)
        return associate_windows(sts, ctx.edges, ctx.occ, ctx.K, ctx.cam, X, gate, m, use_holdout=hold, lag_px=lag,
                                 dark_px=dark)


def _holdout_cost(states, edges, occluders, K, cam, X, gate, m, lag_px=0.0, share=None) -> tuple[float, float, int]:
    """Held-out score at X: mean of min(|d|, gate) over in-view edge points, unmatched
    points counting as the gate (so losing matches cannot look like a better fit);
    and the plain PPRE of the matched ones."""
    share = share or _AssociationShare(states, edges, occluders, K, cam, workers=1)
    assoc = share(states, X, gate, m, use_holdout=True, lag_px=lag_px)
    tot, n, res = 0.0, 0, []
    for a in assoc.values():
        in_view = a.counts.get("in_view", 0) - a.counts.get("hidden", 0)
        r = np.minimum(np.abs(a.residual), gate)
        tot += float(r.sum()) + gate * max(0, in_view - len(a))
        n += max(in_view, len(a))
        res.append(np.abs(a.residual))
    if n == 0:
        return float("nan"), float("nan"), 0
    allr = np.concatenate(res) if res else np.empty(0)
    return tot / n, float(allr.mean()) if allr.size else float("nan"), int(allr.size)


_MIN_WINDOW_ROWS = 10
"""A window enters a round's graph (and the offsets' separability rule) with at least this many
correspondences."""


def _solve_round(states, assoc, K, X, cfg: CalibrateParams, staged: bool, offsets=None, applied=(0.0, 0.0)):
    """One outer round's graph on the round's associations, solved from ``X``.  With ``offsets``
    (:func:`_offset_columns`) the event lag (and dark-side offset) are variables of the graph: each
    centroid is taken back by the shift its association applied (``applied`` = (lag, dark) px) and the
    rows regress on :func:`.event_lag.offset_design`, the offsets starting at ``applied`` under weak priors."""
    from evlcal.factors.graph import CalibrationGraph, GraphOptions, Window

    # LM stops at a relative cost change of 1e-5 (the default 1e-10 spent half the iterations
    # moving X by < 1e-4 deg; the outer loop re-associates anyway).  The robust (Cauchy) rows make it
    # converge linearly, X's distance to the optimum shrinking ~0.6x per iteration: 1e-5 instead of 1e-6
    # stops 1-3 iterations earlier, at most 0.002 deg / 0.16 mm from the optimum (office 3 s + 4 s, all 8
    # rounds; 1.24 -> 1.01 s CPU); the staged first round's rotation and translation stages at 1e-3
    # (they only start the last, "all", stage: 0.45 -> 0.34 s, its X within 0.0001 deg / 0.003 mm)
    edge_offset = None
    if offsets is not None:
        start = np.asarray(applied, np.float64)[:len(offsets)]
        edge_offset = (start, np.array([_LAG_PRIOR_SIGMA_PX, _DARK_PRIOR_SIGMA_PX])[:len(offsets)])
    g = CalibrationGraph(K, GraphOptions(sigma_px=cfg.sigma_px, hand_eye_sigma_rad=cfg.hand_eye_sigma_rad,
                                         relative_error_tol=1e-5, stage_relative_error_tol=1e-3),
                         edge_offset=edge_offset)
    n_rows = 0
    for s in states:
        a = assoc.get(s.k)
        if a is None or len(a) < _MIN_WINDOW_ROWS:
            continue
        edges_pts = s.edge_positions[a.index]
        kw = {}
        if cfg.joint:
            kw = dict(lidar_information=s.pose.information, omega=s.motion.omega,
                      omega_information=omega_information(s.motion, cfg.omega_abs_sigma, cfg.omega_rel_sigma), camera_rotation=s.R_cam)
        c = a.c
        if offsets is not None:
            A = offset_design(a, dark="dark" in offsets)
            c = a.c - (A @ edge_offset[0])[:, None] * a.n  # the centroids before the association's shift
            kw["offset_design"] = A
        g.add_window(Window(index=s.k, t_ns=s.t_k, points=edges_pts, centroids=c, normals=a.n,
                            lidar_pose=s.L, **kw))
        n_rows += len(a)
    if n_rows < 30:
        raise CalibrationError(f"only {n_rows} point-to-edge correspondences in total; the scene shows too few "
                               "edges for a calibration (or the start is far off)")
    sol = g.solve_staged(X) if staged else g.solve(X)
    return sol, n_rows


def _refine(lidar, smap, states, track, edges, occ, K, cam, X, cfg, half_ns, t_ref, progress, i_start, n_starts,
            X_deskew=None, rough=False, timings=None, share=None):
    """The outer loop from one start: associate (gate shrinking), solve, re-deskew, until X settles.

    ``lidar``: the recording's :class:`~evlcal.service.registration.LidarWindows` (the windows'
    points for the re-deskews).  ``X_deskew``: the extrinsic the states' scans were deskewed with (default ``X``);
    ``rough``: their poses are the first quick pass (wide gate, coarse voxels), so deskew/GICP
    is redone after round ``cfg.rough_rounds`` whatever it moved (sooner when X moved more
    than ``cfg.rough_keep_deg`` / ``cfg.rough_keep_m``).  ``timings`` accumulates
    ``relocalisation_s``; ``share``: an :class:`_AssociationShare` for the association of the rounds."""
    X_deskew = X.copy() if X_deskew is None else np.asarray(X_deskew, np.float64).copy()
    share = share or _AssociationShare(states, edges, occ, K, cam, workers=1)
    rounds = []
    sol = None
    lag = float(cfg.event_lag_px)
    share.dark_px = 0.0  # each start estimates its own dark-side offset
    # the event lag (and the dark-side offset) become variables of the graph once X has settled at a
    # narrow gate (far from the solution they would absorb misfit that is not lag: measured, a 10 deg /
    # 0.5 m start went astray); ``offsets`` then names the columns the graph estimates
    offsets, offsets_checked = None, not cfg.estimate_event_lag
    rounds_limit = cfg.max_rounds  # ... at least _OFFSET_ROUNDS rounds from the round that switches them on
    rough_left = bool(rough)  # the states still hold the rough first-pass poses
    for r in range(cfg.max_rounds + _OFFSET_ROUNDS):  # rounds_limit ends it
        gate = float(cfg.gates_px[min(r, len(cfg.gates_px) - 1)])
        applied = (lag, share.dark_px)  # what this round's association moved the centroids by
        while True:
            assoc = share(states, X, gate, cfg.association_m, use_holdout=False, lag_px=lag)
            try:
                sol, n_rows = _solve_round(states, assoc, K, X, cfg, staged=(r == 0), offsets=offsets,
                                           applied=applied)
                break
            except CalibrationError:
                # a start far off finds no edges inside the first gate: widen it (up to 4x) before giving up
                if r > 0 or gate >= 4 * float(cfg.gates_px[0]):
                    raise
                gate *= 2.0
        X_new = sol.T_lidar_camera
        d_deg, d_m = _delta(X, X_new)
        switch = {}
        if not offsets_checked and gate <= cfg.lag_gate_px and d_deg < cfg.lag_settled_deg \
                and d_m < cfg.lag_settled_m:
            # settled: from this round's association on, the offsets are estimated with X (solved again)
            offsets_checked = True
            rounds_limit = max(rounds_limit, r + _OFFSET_ROUNDS)
            offsets, switch = _offset_columns(assoc, sol, cfg)
            if offsets is not None:
                sol, n_rows = _solve_round(states, assoc, K, X, cfg, staged=False, offsets=offsets, applied=applied)
                X_new = sol.T_lidar_camera
                d_deg, d_m = _delta(X, X_new)
        rounds.append({"round": r, "gate_px": gate, "correspondences": n_rows, "moved_deg": d_deg, "moved_m": d_m,
                       "ppre_px": float(sol.reprojection.ppre_px), **switch})
        X = X_new
        if cfg.joint:
            for s in states:
                if s.k in sol.lidar_poses:
                    s.L = np.asarray(sol.lidar_poses[s.k], np.float64)
            dd, dm = _delta(X_deskew, X)
            if rough_left:
                # the rough poses serve the first rough_rounds rounds, unless X moved so far that
                # their deskew is off (its lever arm: a 5 cm error moves points 50 ms from t_k at
                # 3 rad/s by 7 mm); then every window is deskewed again and refined
                redo = r + 1 >= cfg.rough_rounds or dd > cfg.rough_keep_deg or dm > cfg.rough_keep_m
            else:
                redo = dd > cfg.redeskew_deg or dm > cfg.redeskew_m
            if redo:
                t_l = time.perf_counter()
                # from the current poses: the narrow gate alone, unless the extrinsic rotation
                # moved so far that the deskew changed more than it is sure to cover (at 3 rad/s
                # a 5 deg change moves points 50 ms from t_k by ~1.3 cm per metre of range); once
                # the poses are refined ones, from those (cfg.refine_from_gicp); and when X moved
                # little since, to first order (no GICP: cfg.redeskew_linear_deg / _m)
                linear = not rough_left and dd <= cfg.redeskew_linear_deg and dm <= cfg.redeskew_linear_m
                _localise(lidar, smap, states, track, X, half_ns, t_ref, redo_all=False,
                          passes_initial="refine" if dd <= 5.0 else "all", workers=max(1, int(cfg.workers)),
                          from_gicp=bool(cfg.refine_from_gicp) and not rough_left and dd <= 5.0,
                          shift_from=X_deskew if linear else None)
                rough_left = False
                if timings is not None:
                    timings["relocalisation_s"] = timings.get("relocalisation_s", 0.0) + time.perf_counter() - t_l
                X_deskew = X.copy()
                rounds[-1]["redeskew"] = True
        step = 0.0
        if offsets is not None:
            # the offsets the graph estimated: the next association moves the centroids by them
            est = _offset_estimate(sol, offsets, applied)
            lag, share.dark_px = est["lag_px"], est.get("dark_px", share.dark_px)
            step = max(abs(est["step_lag_px"]), abs(est.get("step_dark_px", 0.0)))
            rounds[-1]["event_lag"] = est
        progress(0.65 + 0.3 * (i_start + min(1.0, (r + 1) / cfg.max_rounds)) / n_starts,
                 f"start {i_start + 1}/{n_starts} round {r + 1}: gate {gate:.1f} px, {n_rows} matches")
        converged = r >= len(cfg.gates_px) - 1 and not rounds[-1].get("redeskew") and d_deg < cfg.converge_deg \
            and d_m < cfg.converge_m and step < cfg.converge_lag_px and offsets_checked
        if converged:
            rounds[-1]["converged"] = True
        if converged or r + 1 >= rounds_limit:
            break
    return X, sol, rounds, lag


def _polarity_cmax_config(cfg):
    """The motion stage's contrast-maximisation configuration (its sharp images), for :func:`edge_polarity`."""
    from .cmax import CmaxConfig

    return CmaxConfig(max_events=int(min(cfg.cmax_max_events, cfg.cmax_fit_events)),
                      image_max_events=int(cfg.cmax_max_events))


_OFFSET_ROUNDS = 3
"""Outer rounds a start gets from the round that switches the offsets on (the switching round itself
included), beyond ``max_rounds`` where that is later: measured (office and lab, 3 s + 4 s and 1 s +
1.5 s), X and the offsets mostly settle (steps < 0.02 px, 0.02 deg / 2 mm) in the round after it.
Not more: a start that keeps moving along the x-rotation / y-translation valley drifts further with
more rounds and can end where the held-out PPRE no longer shows it (a 3 deg / 0.2 m trial of the
office 3 s + 4 s: 0.145 deg / 1.46 cm after 11 rounds, held out 0.395 px, under the doubt threshold;
stopped after 8 it scores 0.52 px, and the next start ends 0.070 deg / 0.20 cm off)."""

_LAG_PRIOR_SIGMA_PX = 1.0
_DARK_PRIOR_SIGMA_PX = 0.5
"""Sigmas of the weak priors on the graph's event lag and dark-side offset, at the values the round's
association applied (information 1 and 4 px^-2 against ~10^3 of the rows: a damping, not a bias)."""


def _offset_columns(assoc, sol, cfg) -> tuple[tuple | None, dict]:
    """Which edge offsets the graph estimates from this round on (``("lag",)``, ``("lag", "dark")``
    or None: :func:`.event_lag.separable_offsets` on the round's fitted associations) and the round's
    record of the decision.  The dark-side offset also needs the joint graph and X well determined
    without it (:func:`_dark_side_allowed` on this solution): elsewhere it soaks up the misfit of a
    wrong X (lab seed 2, 1 s + 1.5 s: -0.17..-0.20 px where the truth says -0.03)."""
    dark_wanted = bool(cfg.joint and cfg.estimate_dark_side)
    cols, rec = separable_offsets([a for a in assoc.values() if len(a) >= _MIN_WINDOW_ROWS], dark_wanted)
    out = {"offsets_separable": rec} if cols is not None else {"event_lag": {**rec, "applied": False}}
    if dark_wanted and cols is not None:
        allowed = cols == ("lag", "dark") and _dark_side_allowed(sol, cfg)
        out["dark_side_allowed"] = bool(allowed)
        cols = cols if allowed else ("lag",)
    return cols, out


def _offset_estimate(sol, offsets, applied) -> dict:
    """The round's record of the offsets the graph estimated (px), clipped to the physical bounds
    (``_LAG_BOUNDS_PX``, ``_DARK_BOUNDS_PX``), with their steps from ``applied`` (lag, dark)."""
    o = np.asarray(sol.edge_offset, np.float64)
    lag = float(np.clip(o[0], *_LAG_BOUNDS_PX))
    rec = {"lag_px": lag, "step_lag_px": lag - float(applied[0]), "in_graph": list(offsets), "applied": True}
    if "dark" in offsets:
        dark = float(np.clip(o[1], *_DARK_BOUNDS_PX))
        rec.update(dark_px=dark, step_dark_px=dark - float(applied[1]))
    return rec


_LAG_BOUNDS_PX = (-0.5, 1.5)
_DARK_BOUNDS_PX = (-0.6, 0.6)


def _dark_side_allowed(sol, cfg) -> bool:
    """Whether X is determined well enough without the dark-side offset to estimate it:
    the status the result would get from this (lag-only) solution is ``ok``, not
    ``ill_conditioned`` (the covariance and observability rule of :func:`_calibrate`)."""
    from evlcal.factors.graph import observability_report

    try:
        # the result's own (two-way) covariance: on the 12 Avia test recordings only lab seed 2
        # 1 s + 1.5 s decides otherwise than with the former window-clustered one - not allowed now,
        # as it was designed for (0.325 deg / 2.86 cm -> 0.267 / 2.31, still ill_conditioned; RESULTS,
        # "Ninth session")
        cov = extrinsic_covariance(sol, cfg.systematic_floor_deg, cfg.systematic_floor_m)[0]
        obs = observability_report(np.linalg.inv(cov), cov, sol.observability.length_scale_m,
                                   max_std_rotation_deg=cfg.max_std_rotation_deg,
                                   max_std_translation_m=cfg.max_std_translation_m)
    except (EvlcalError, ValueError, np.linalg.LinAlgError):
        return False
    return not obs.ill_conditioned


def _score(c) -> tuple[float, float]:
    """(held-out cost, held-out PPRE) of a tried start, NaN as +inf (never the best, always doubtful)."""
    hc, hp = c["holdout"][0], c["holdout"][1]
    return (float(hc) if np.isfinite(hc) else np.inf), (float(hp) if np.isfinite(hp) else np.inf)


def _trusted(c, cfg) -> bool:
    """Whether a tried start ends the search: its held-out PPRE at most ``cfg.doubt_holdout_ppre_px``
    and its outer loop converged.  One that ran out of rounds still moving may be sliding along the
    x-rotation / y-translation valley, where the held-out PPRE need not show it (3 deg / 0.2 m, office
    3 s + 4 s: a first start 0.114 deg / 1.06 cm off, held out 0.376 px, its last round moving X
    0.11 deg; the next start ended 0.068 deg / 0.20 cm off and won)."""
    return bool(np.isfinite(c["holdout"][1]) and c["holdout"][1] <= cfg.doubt_holdout_ppre_px
                and c["rounds"] and c["rounds"][-1].get("converged"))


def _restarts_while_doubtful(tried, lidar, smap, states, track, edges, occ, K, cam, cfg, half_ns, t_ref,
                             progress, gate_final, timings, share=None):
    """Step 5b: while the best start so far is doubtful (held-out PPRE above
    ``cfg.doubt_holdout_ppre_px``), at most ``cfg.doubt_restarts`` further starts from the best
    extrinsic itself: every window deskewed and registered afresh with it (full GICP), the
    event lag started at the best start's estimate, the gates from the widest again.

    Why: from 10 deg / 0.5 m (and 1 in 40 from 3 deg / 0.2 m) both the given start and the
    motion pivot can end 2-2.7 cm along camera y / 0.2-0.25 deg about camera x off (a flat
    valley of the point-to-edge cost, with the event lag estimated low, 0.26 px instead of
    0.38, there), with poses first localised under the far-off start.  Restarted from that
    estimate the outer loop came back to 0.3-1.0 cm in 6 of 6 tries (office 3 s + 4 s);
    a restart from a good estimate can also slide into the valley, which the held-out
    cost (unmatched points counting as the gate) ranks below.  Returns ``tried`` with the
    restarts appended (named ``restart_1``, ...); the caller keeps the lowest held-out cost."""
    best = min(tried, key=lambda c_: _score(c_)[0])
    n_done = 0
    # (held-out PPRE alone: a restart that must also converge was tried - 10 deg / 0.5 m, trial 0 of the office
    # 3 s + 4 s: restart_2 converged 0.172 deg / 1.71 cm off, at a held-out cost above restart_1's)
    while n_done < max(0, int(cfg.doubt_restarts)) and _score(best)[1] > cfg.doubt_holdout_ppre_px:
        n_done += 1
        name = f"restart_{n_done}"
        X_b = np.asarray(best["X"], np.float64).copy()
        t_l = time.perf_counter()
        st = [replace(s_) for s_ in states]
        _localise(lidar, smap, st, track, X_b, half_ns, t_ref, workers=max(1, int(cfg.workers)))
        timings["relocalisation_s"] = timings.get("relocalisation_s", 0.0) + time.perf_counter() - t_l
        cfg_r = replace(cfg, event_lag_px=float(best["lag"]))
        try:
            X_fin, sol_i, rounds_i, lag_i = _refine(lidar, smap, st, track, edges, occ, K, cam, X_b, cfg_r, half_ns,
                                                    t_ref, progress, 0, 1, X_deskew=X_b, rough=False, timings=timings,
                                                    share=share)
        except CalibrationError:
            break  # the best start's own neighbourhood gives nothing to fit: keep what we have
        cost = _holdout_cost(st, edges, occ, K, cam, X_fin, gate_final, cfg.association_m, lag_i, share=share)
        cand = {"start": name, "X": X_fin, "sol": sol_i, "rounds": rounds_i, "states": st, "holdout": cost,
                "lag": lag_i, "dark": share.dark_px}
        tried.append(cand)
        if _score(cand)[0] >= _score(best)[0]:
            break  # no better: a further restart from the same estimate would repeat this one
        best = cand
    return tried


def calibrate(recording: Recording, params: CalibrateParams | dict | None = None,
              progress: ProgressFn | None = None, *, prepared: "Prepared | None" = None) -> CalibrationResult:
    """Calibrate ``T_lidar_camera`` from one recording (see the module doc).

    ``prepared`` (from :func:`prepare` with the same stage parameters) skips the static
    stage and contrast maximisation - for many starts on one recording."""
    from evlcal.factors.errors import FactorInputError

    try:
        return _calibrate(recording, params, progress, prepared)
    except FactorInputError as exc:
        raise CalibrationError(f"factor graph input: {exc}") from None


_PREPARED_KEYS = ("static_interval_ns", "motion_interval_ns", "window_spacing_ns", "window_duration_ns",
                  "max_windows", "cmax_max_events", "cmax_fit_events", "min_edge_linearity", "registration_refine",
                  "refine_scan_voxel_m", "registration_wide", "joint")


@dataclass
class Prepared:
    """What does not depend on the start extrinsic: static stage, edge cloud, registration
    map, contrast maximisation of every window, rotation track.  Computed once by
    :func:`prepare` and shared by many calibrations of the same recording (robustness trials)."""

    key: dict
    static: object  # edges.StaticEdges
    edges: object  # edges.EdgeCloud
    smap: object  # registration.StaticMap
    occluders: np.ndarray
    plan: object
    motions: list
    track: object
    R_abs: np.ndarray
    motion_interval: tuple
    timings: dict
    diag: dict
    # the LiDAR windows' points, read once for every pass and every calibration from this preparation
    lidar_windows: object = None  # registration.LidarWindows


def _check_recording(recording: Recording) -> None:
    if recording.camera is None:
        raise CalibrationError(f"recording {recording.source!r} has no camera intrinsics; give --camera FILE.yaml")
    if not recording.lidar.deskewable:
        raise CalibrationError(f"recording {recording.source!r} has no per-point LiDAR time; its scans cannot be "
                               "deskewed, so the motion stage cannot be used")


@single_threaded_blas()  # numpy's BLAS threads only spin here (parallel.py); the same results
def prepare(recording: Recording, params: CalibrateParams | dict | None = None,
            progress: ProgressFn | None = None) -> Prepared:
    """Stages 1-2 (static stage, edges, map, contrast maximisation) for :func:`calibrate`'s ``prepared=``."""
    from .registration import LidarWindows, RegistrationConfig, StaticMap, map_points, share_map
    from .static_stage import find_static_interval, start_static_edges

    from . import parallel

    cfg = params if isinstance(params, CalibrateParams) else CalibrateParams.from_dict(params)
    prog = progress if isinstance(progress, _Progress) else _Progress(progress)
    _check_recording(recording)
    parallel.warm_up(max(0, int(cfg.workers) - 1))  # the helper starts while the static stage runs
    timings: dict = {}
    diag: dict = {}
    prog(0.0, "static stage: interval, static cloud, edges")
    t = time.perf_counter()
    iv = find_static_interval(recording, tuple(cfg.static_interval_ns) if cfg.static_interval_ns else None)
    # the motion stage's helper starts on its windows while this process extracts the edges
    job = start_motion_stage(recording, cfg, iv.t1_ns)
    t_job = time.perf_counter() - t
    try:
        # the static cloud here; its edges in the helper after its share of contrast maximisation, or here
        # after this process's share if that ends first (whichever is free first)
        ej = start_static_edges(recording, iv, cfg.workers)
        for name in ("registration_refine", "registration_wide"):
            if getattr(cfg, name) not in ("GICP", "VGICP"):
                raise CalibrationError(f"{name} {getattr(cfg, name)!r} is not one of GICP, VGICP")
    except BaseException:
        job.cancel()
        raise
    timings["static_stage_s"] = time.perf_counter() - t - t_job
    try:
        smap = StaticMap(ej.cloud.xyz, RegistrationConfig(
            refine_registration_type=cfg.registration_refine, scan_voxel_m=float(cfg.refine_scan_voxel_m),
            wide_registration_type=cfg.registration_wide if cfg.joint else "GICP"))
        share_map(smap, cfg.workers)  # the helper builds its copy after its contrast maximisation and the edges
        occ = map_points(smap)  # z-buffer occluders: the voxel-downsampled static cloud
    except BaseException:
        job.cancel()
        ej.cancel()
        raise
    prog(0.15, f"static stage: {len(ej.cloud)} points")
    t = time.perf_counter()
    motion_error = None
    try:
        # the edges here after this process's share of contrast maximisation if the helper has not begun them
        plan, motions, track, R_abs, mi = finish_motion_stage(job, prog, meanwhile=ej.take_here)
    except CalibrationError as exc:  # raised after the static stage's own error, as when that ran first
        motion_error = exc
    except BaseException:
        ej.cancel()
        raise
    timings["motion_stage_s"] = time.perf_counter() - t + t_job
    t = time.perf_counter()
    se = ej.result()
    timings["static_stage_s"] += time.perf_counter() - t  # waiting for the helper's edges
    edges = se.result.edges
    if cfg.min_edge_linearity > 0:
        edges = edges[edges.linearity >= cfg.min_edge_linearity]
    if len(edges) < 50:
        raise CalibrationError(f"only {len(edges)} edge points in the static cloud; the scene has too few edges")
    if motion_error is not None:
        raise motion_error
    diag["static_stage"] = se.summary()
    diag["static_stage"].pop("params", None)
    prog(0.5, f"static stage: {len(se.cloud)} points, {len(edges)} edge points")
    diag["motion_stage"] = {"plan": plan.to_dict(), "windows_converged": len(motions),
                            "windows_planned": len(plan.windows)}
    key = {k: getattr(cfg, k) for k in _PREPARED_KEYS}
    return Prepared(key, se, edges, smap, occ, plan, motions, track, R_abs, mi, timings, diag,
                    LidarWindows(recording))


@single_threaded_blas()  # (see prepare)
def _calibrate(recording: Recording, params, progress_fn, prepared: Prepared | None = None) -> CalibrationResult:
    from evlcal.factors.graph import observability_report

    t_start = time.perf_counter()
    cfg = params if isinstance(params, CalibrateParams) else CalibrateParams.from_dict(params)
    progress = _Progress(progress_fn)
    _check_recording(recording)
    cam = recording.camera
    K = cam.K
    X0 = nominal_extrinsic() if cfg.init is None else np.asarray(cfg.init, np.float64).reshape(4, 4)
    if prepared is None:
        prepared = prepare(recording, cfg, progress)
    else:
        want = {k: getattr(cfg, k) for k in _PREPARED_KEYS}
        if want != prepared.key:
            diff = sorted(k for k in want if want[k] != prepared.key[k])
            raise CalibrationError(f"prepared data was made with other parameters ({', '.join(diff)})")
    se, edges, smap, occ = prepared.static, prepared.edges, prepared.smap, prepared.occluders
    # every deskew/GICP pass below reads the windows through it (each window read once)
    lidar = prepared.lidar_windows
    if lidar is None:
        from .registration import LidarWindows

        lidar = LidarWindows(recording)
    motions, track, R_abs = prepared.motions, prepared.track, prepared.R_abs
    timings = dict(prepared.timings)
    diag: dict = {k: dict(v) for k, v in prepared.diag.items()}
    states = []
    for i, (mo, R) in enumerate(zip(motions, R_abs)):
        st = WindowState(i, int(mo.t_k), mo, mo.edges.uv if mo.edges is not None else np.empty((0, 2)), R)
        st.holdout = cfg.holdout_every > 0 and (i % cfg.holdout_every) == cfg.holdout_every // 2
        st.edge_positions = edges.positions
        pol = None
        if cfg.joint and cfg.estimate_dark_side and cfg.estimate_event_lag and mo.edges is not None and len(mo.edges):
            if mo.edges.polarity is None:  # kept on the prepared motions: computed once per recording
                mo.edges.polarity = edge_polarity(cam, _polarity_cmax_config(cfg), recording.events(int(mo.t0), int(mo.t1)),
                                                  int(mo.t_k), mo.omega, mo.edges.uv, accel=mo.accel)
            pol = mo.edges.polarity
        st.event_index = EventIndex(st.edge_px, pol)  # shared by every start and round
        states.append(st)

    # 3. LiDAR localisation ---------------------------------------------------------
    # With the motion rotation this first pass feeds the closed-form hand-eye rotation, the
    # pivot and the first rough_rounds outer rounds only: one wide-gate pass per window on 15 cm
    # voxels (registration_wide; GICP on 10 cm for the paper's pipeline, which keeps them); after those rounds every
    # window is deskewed again and refined (narrow gate, full resolution) from these poses.
    half_ns = 50_000_000
    t = time.perf_counter()
    t_ref = prepared.motion_interval[0]
    rough = bool(cfg.motion_rotation)
    if rough:
        _localise(lidar, smap, states, track, X0, half_ns, t_ref, passes="wide",
                  scan_voxel_m=_ROUGH_VOXEL_M if cfg.joint else _ROUGH_VOXEL_FIXED_M, workers=max(1, int(cfg.workers)))
    else:
        _localise(lidar, smap, states, track, X0, half_ns, t_ref, workers=max(1, int(cfg.workers)))
    progress(0.6, "LiDAR scans deskewed and registered")

    # 4. rotation from the motion ---------------------------------------------------
    X = X0.copy()
    if cfg.motion_rotation:
        from evlcal.factors.rotation import hand_eye_rotation

        ok = [s for s in states if s.pose.ok and rotation_angle_deg(s.R_cam) > 2.0]
        if len(ok) >= 3:
            try:
                R_X = hand_eye_rotation(np.array([s.L[:3, :3] for s in ok]), np.array([s.R_cam for s in ok]))
                X[:3, :3] = R_X
                diag["motion_rotation"] = {"pairs": len(ok), "moved_deg": _delta(X0, X)[0]}
            except EvlcalError as exc:
                diag["motion_rotation"] = {"skipped": str(exc)}
            except ValueError as exc:  # FactorInputError: too little rotation
                diag["motion_rotation"] = {"skipped": str(exc)}
        else:
            diag["motion_rotation"] = {"skipped": f"only {len(ok)} windows rotated > 2 deg with a good scan"}
    timings["localisation_s"] = time.perf_counter() - t
    n_ok = sum(1 for s in states if s.pose.ok)
    diag["localisation"] = {"windows_ok": n_ok, "windows": len(states),
                            "failures": [s.pose.reason for s in states if not s.pose.ok][:10]}
    if n_ok < 3:
        reasons = sorted({s.pose.reason for s in states if not s.pose.ok})
        raise CalibrationError(f"GICP localised only {n_ok} of {len(states)} windows against the static cloud "
                               f"({'; '.join(reasons[:3])})")

    # 5. outer loop, from one or more starts ------------------------------------------
    t = time.perf_counter()
    X_start = X.copy()
    gate_final = float(cfg.gates_px[-1])
    starts = [("start", X_start)]
    if cfg.motion_translation:
        c = pivot_from_motion(states)
        if c is not None and np.linalg.norm(c - X_start[:3, 3]) > 0.02:
            Xm = X_start.copy()
            Xm[:3, 3] = c
            # with no start given (the nominal's zero translation is only a guess) the pivot goes first
            starts.insert(0 if cfg.init is None else len(starts), ("motion_translation", Xm))
            diag["motion_translation"] = {"pivot_lidar_m": c.tolist(),
                                          "moved_m": float(np.linalg.norm(c - X_start[:3, 3]))}
    tried, start_errors, skipped = [], [], []
    share = _AssociationShare(states, edges, occ, K, cam, cfg.workers)
    n_starts = min(len(starts), max(1, cfg.starts))
    for i_start, (name, X_init) in enumerate(starts[:n_starts]):
        if tried:
            b = min(tried, key=lambda c_: c_["holdout"][0] if np.isfinite(c_["holdout"][0]) else np.inf)
            if _trusted(b, cfg):
                skipped.append(name)  # the best start so far is not doubtful and converged: the others are not run
                continue
        st = [replace(s_) for s_ in states]
        try:
            X_fin, sol_i, rounds_i, lag_i = _refine(lidar, smap, st, track, edges, occ, K, cam, X_init, cfg, half_ns,
                                             t_ref, progress, i_start, n_starts, X_deskew=X0, rough=rough,
                                             timings=timings, share=share)
        except CalibrationError as exc:  # this start found nothing to fit; another one may
            start_errors.append({"start": name, "error": str(exc)})
            continue
        cost = _holdout_cost(st, edges, occ, K, cam, X_fin, gate_final, cfg.association_m, lag_i, share=share)
        tried.append({"start": name, "X": X_fin, "sol": sol_i, "rounds": rounds_i, "states": st, "holdout": cost,
                      "lag": lag_i, "dark": share.dark_px})
    diag["starts_skipped"] = skipped
    if not tried:
        raise CalibrationError("; ".join(f"start {e['start']}: {e['error']}" for e in start_errors))
    tried = _restarts_while_doubtful(tried, lidar, smap, states, track, edges, occ, K, cam, cfg, half_ns, t_ref,
                                     progress, gate_final, timings, share=share)
    diag["start_errors"] = start_errors
    diag["starts"] = [{"start": c_["start"], "holdout_cost": c_["holdout"][0], "holdout_ppre_px": c_["holdout"][1],
                       "ppre_px": float(c_["sol"].reprojection.ppre_px), "rounds": len(c_["rounds"]),
                       "T_lidar_camera": c_["X"].tolist()} for c_ in tried]
    best = min(tried, key=lambda c_: c_["holdout"][0] if np.isfinite(c_["holdout"][0]) else np.inf)
    X, sol, rounds, states, hold_end = best["X"], best["sol"], best["rounds"], best["states"], best["holdout"]
    # the start scored on the same LiDAR poses as the end (the refined, re-deskewed ones), so
    # only the extrinsic differs between the two costs (and with the lag the refinement found)
    share.dark_px = float(best.get("dark", 0.0))
    diag["dark_side_px"] = share.dark_px
    hold_start = _holdout_cost(states, edges, occ, K, cam, X_start, gate_final, cfg.association_m, best["lag"],
                               share=share)
    diag["event_lag_px"] = best["lag"]
    doubtful = _score(best)[1] > cfg.doubt_holdout_ppre_px
    diag["doubtful"] = bool(doubtful)
    timings["estimation_s"] = time.perf_counter() - t
    rejected = bool(np.isfinite(hold_start[0]) and np.isfinite(hold_end[0]) and hold_end[0] > hold_start[0])

    # 6. covariance and observability ---------------------------------------------------
    cov, cov_marg, cov_cl, cov_note = extrinsic_covariance(sol, cfg.systematic_floor_deg, cfg.systematic_floor_m)
    if cov_note:
        diag["covariance_note"] = cov_note
    info = np.linalg.inv(cov)
    # observability against the accuracy the calibration is for: a direction whose 1-sigma
    # (statistics and floor) exceeds max_std_rotation_deg / max_std_translation_m is weak
    obs = observability_report(info, cov, sol.observability.length_scale_m,
                               max_std_rotation_deg=cfg.max_std_rotation_deg,
                               max_std_translation_m=cfg.max_std_translation_m)
    status = "ill_conditioned" if obs.ill_conditioned else "ok"
    reason = ""
    if obs.ill_conditioned:
        weak = "; ".join(f"{w.name} (1 sigma moves {w.rotation_deg:.2f} deg / {100 * w.translation_m:.1f} cm)"
                         for w in obs.weak_directions)
        reason = (f"the scene does not constrain the extrinsic to {cfg.max_std_rotation_deg:g} deg / "
                  f"{100 * cfg.max_std_translation_m:g} cm (1 sigma) along: {weak}; edges at more depths and "
                  f"rotation about more axes would help")
    X_out = X
    if rejected:
        X_out = X_start
        status, reason = "failed", "the refinement made the held-out windows worse; the start is returned"
    elif np.isfinite(hold_end[1]) and hold_end[1] > cfg.max_holdout_ppre_px:
        misfit = (f"held-out PPRE {hold_end[1]:.2f} px exceeds {cfg.max_holdout_ppre_px} px: the edges do not "
                  f"line up on windows left out of the fit")
        if obs.ill_conditioned:
            # the weak directions explain the misfit (the fit slides along them): the scene is the cause
            reason = f"{reason}; {misfit}"
        else:
            status, reason = "failed", f"{misfit} (not converged, or a wrong basin)"
    if status == "ok" and doubtful:
        # still doubtful after the restarts: the fit may sit in a valley of the cost whose width the
        # covariance cannot show (its statistics are between windows; a bias every window shares is not
        # in them).  Measured (RESULTS, "eighth session"): the 32-ring spinning LiDAR, 3 s + 4 s, office 0
        # `ok` 0.39 deg / 4.3 cm off (NEES 46, held-out PPRE 0.66 px); with GICP settings tried that session
        # also lab 0 (0.27 deg / 0.46 cm, NEES 29) and Avia 1 s + 1.5 s lab 2 (0.29 deg / 2.7 cm, NEES 23);
        # no Avia recording of the tests is `ok` and doubtful
        status = "ill_conditioned"
        reason = (f"held-out PPRE {_score(best)[1]:.2f} px stayed above {cfg.doubt_holdout_ppre_px:g} px through "
                  f"{len(tried)} start(s): the fit may sit in a flat valley of the cost, which the covariance "
                  "does not show; treat the estimate as rough")
    sd = np.sqrt(np.diag(cov))
    import gtsam

    q = gtsam.Rot3(X_out[:3, :3]).toQuaternion()
    hold_res = hold_end if not rejected else hold_start
    doc = {
        "schema": RESULT_SCHEMA,
        "T_lidar_camera": X_out.tolist(),
        "quaternion_wxyz": [q.w(), q.x(), q.y(), q.z()],
        "translation_m": [float(v) for v in X_out[:3, 3]],
        "covariance": cov.tolist(),
        "covariance_tangent": "[rotation(3) rad, translation(3) m], right perturbation X*Exp(d) (camera frame)",
        "std_rotation_deg": [float(v) for v in np.degrees(sd[:3])],
        "std_translation_m": [float(v) for v in sd[3:]],
        "status": status,
        "status_reason": reason,
        "ppre_px": float(sol.reprojection.ppre_px),
        "ppre_holdout_px": hold_res[1] if np.isfinite(hold_res[1]) else None,
        "windows_used": int(sum(1 for s in states if not s.holdout and s.pose.ok)),
        "windows_holdout": int(sum(1 for s in states if s.holdout)),
        "edge_points": int(len(edges)),
        "elapsed_s": time.perf_counter() - t_start,
        "init": X0.tolist(),
        "observability": obs.to_dict(),
        "diagnostics": {
            **diag,
            "rounds": rounds,
            "holdout": {"cost_start": hold_start[0], "cost_end": hold_end[0], "ppre_start_px": hold_start[1],
                        "ppre_end_px": hold_end[1], "refinement_rejected": rejected},
            "covariance": {"marginal_std": np.sqrt(np.diag(cov_marg)).tolist(),
                           "clustered_std": np.sqrt(np.clip(np.diag(cov_cl), 0, None)).tolist(),
                           "floor_deg_m": [cfg.systematic_floor_deg, cfg.systematic_floor_m]},
            "timings_s": timings,
            "params": cfg.to_dict(),
        },
    }
    doc = json_safe(doc)
    progress(1.0, f"done: {status}")
    del info
    return CalibrationResult(doc, X_out, cov, status, {"states": states, "edges": edges, "static": se,
                                                       "solution": sol, "X_start": X_start})


# --------------------------------------------------------------------------- the service's engine

def _engine_parameters() -> dict:
    """Every :class:`CalibrateParams` field as a node parameter ``(type, default, help)``,
    except those the node's common parameters already cover (init, intervals)."""
    d = CalibrateParams()
    out = {}
    for name in CalibrateParams.__dataclass_fields__:
        if name in ("init", "static_interval_ns", "motion_interval_ns"):
            continue
        v = getattr(d, name)
        typ = list if isinstance(v, tuple) else (int if v is None else type(v))
        out[name] = (typ, None, f"CalibrateParams.{name} (default {v!r})")
    return out


PARAMETERS = _engine_parameters()
"""The engine's own calibrate parameters, beside the node's common ones (protocol.CALIBRATE_PARAMETERS)."""


def service_engine(recording: Recording, params: dict, progress: ProgressFn) -> dict:
    """The zenoh node's engine: the node's query parameters -> :func:`calibrate` -> result document.

    ``t0_ns``/``t1_ns`` crop the buffered recording; ``initial`` [rx, ry, rz, tx, ty, tz]
    (rotation vector rad, translation m) is the start ``T_lidar_camera``; ``max_iterations``
    the outer rounds; ``window_ms`` a fixed event-window duration; the rest as
    :class:`CalibrateParams`.
    """
    import gtsam

    from .recording import CroppedRecording

    p = {k: v for k, v in dict(params or {}).items() if v is not None}
    t0, t1 = p.pop("t0_ns", None), p.pop("t1_ns", None)
    if t0 is not None or t1 is not None:
        recording = CroppedRecording(recording, t0, t1)
    if "initial" in p:
        v = np.asarray(p.pop("initial"), np.float64)
        p["init"] = gtsam.Pose3(gtsam.Rot3.Expmap(v[:3]), v[3:]).matrix().tolist()
    if "max_iterations" in p:
        p["max_rounds"] = int(p.pop("max_iterations"))
    if "window_ms" in p:
        p["window_duration_ns"] = int(round(float(p.pop("window_ms")) * 1e6))
    return calibrate(recording, p, progress).document
