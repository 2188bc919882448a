"""The paper's robustness protocol (Sec. IV-B, Fig. 7): calibrate from many perturbed starts.

Starts: the centre extrinsic ``C`` (the nominal, or any ``T_lidar_camera``) rotated by
``rot_deg`` about a uniformly random axis (right perturbation, camera frame:
``R = R_C Exp(theta a)``) and translated by ``trans_m`` along a uniformly random direction
(LiDAR frame: ``t = t_C + trans_m d``), from one seeded generator.

Deviations (what the figure shows, "devoid of the nominal part"): for an extrinsic ``T``
against the centre ``C``, ``[roll, pitch, yaw]`` = ``Log(R_T R_C^T)`` in degrees (rotation
vector in the LiDAR frame: about LiDAR x, y, z) and ``[x, y, z] = t_T - t_C`` in metres.
Errors against a truth ``G``: the angle of ``R_G^T R_T`` (deg) and ``|t_T - t_G|`` (m).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from evlcal.service.errors import CalibrationError, EvlcalError

from .extrinsic_io import rotation_exp as _exp
from .extrinsic_io import rotation_log as _log

__all__ = ["SCHEMA", "perturbed_starts", "deviation", "extrinsic_error", "run_trials", "summarise"]

SCHEMA = "evlcal.robustness/1"


def perturbed_starts(center: np.ndarray, n: int, rot_deg: float, trans_m: float, seed: int = 0) -> np.ndarray:
    """(n,4,4) starts around ``center`` (module doc)."""
    if n < 1:
        raise CalibrationError(f"robustness trials = {n}: need at least 1")
    if not (np.isfinite(rot_deg) and rot_deg >= 0 and np.isfinite(trans_m) and trans_m >= 0):
        raise CalibrationError(f"robustness perturbation rot_deg = {rot_deg!r}, trans_m = {trans_m!r}: "
                               "must be finite and >= 0")
    C = np.asarray(center, np.float64).reshape(4, 4)
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    out = np.repeat(C[None], n, axis=0)
    for i in range(n):  # n is the number of trials (tens), not data
        out[i, :3, :3] = C[:3, :3] @ _exp(np.radians(rot_deg) * axes[i])
        out[i, :3, 3] = C[:3, 3] + trans_m * dirs[i]
    return out


def deviation(T: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(6,) ``[roll, pitch, yaw]`` deg (LiDAR-frame rotation vector) and ``[x, y, z]`` m of ``T`` from ``center``."""
    T = np.asarray(T, np.float64).reshape(4, 4)
    C = np.asarray(center, np.float64).reshape(4, 4)
    return np.concatenate([np.degrees(_log(T[:3, :3] @ C[:3, :3].T)), T[:3, 3] - C[:3, 3]])


def extrinsic_error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error m) of ``T`` against ``truth``."""
    T = np.asarray(T, np.float64).reshape(4, 4)
    G = np.asarray(truth, np.float64).reshape(4, 4)
    return float(np.degrees(np.linalg.norm(_log(G[:3, :3].T @ T[:3, :3])))), float(np.linalg.norm(T[:3, 3] - G[:3, 3]))


TrialProgress = Callable[[int, float, str], None]


def run_trials(recording, starts: np.ndarray, params: dict | None = None, *, center: np.ndarray,
               truth: np.ndarray | None = None, tol_deg: float = 0.2, tol_m: float = 0.02,
               progress: TrialProgress | None = None) -> list[dict]:
    """Calibrate ``recording`` once per start; one dict per trial.  A trial whose calibration
    raises an :class:`EvlcalError` is recorded with status ``error`` and its message.
    ``progress(trial, fraction, message)`` follows each calibration."""
    from evlcal.service.calibrator import calibrate, prepare

    # the static stage and contrast maximisation do not depend on the start: once for all trials
    prepared = prepare(recording, dict(params or {}))
    trials = []
    for i, X0 in enumerate(np.asarray(starts, np.float64)):
        p = dict(params or {})
        p["init"] = X0.tolist()
        t = time.perf_counter()
        c0 = time.process_time()
        cb = None if progress is None else (lambda f, m, i=i: progress(i, f, m))
        rec = {"trial": i, "start": X0.tolist(), "start_deviation": deviation(X0, center).tolist()}
        try:
            res = calibrate(recording, p, progress=cb, prepared=prepared)
        except EvlcalError as exc:
            rec.update(status="error", error=str(exc), result=None, result_deviation=None,
                       elapsed_s=time.perf_counter() - t, cpu_s=time.process_time() - c0)
            if truth is not None:
                e0 = extrinsic_error(X0, truth)
                rec.update(start_error_deg=e0[0], start_error_m=e0[1], error_deg=None, error_m=None,
                           within_tolerance=False)
            trials.append(rec)
            continue
        doc = res.document
        diag = doc.get("diagnostics", {})
        X = np.asarray(res.T_lidar_camera, np.float64)
        rec.update(status=res.status, result=X.tolist(), result_deviation=deviation(X, center).tolist(),
                   std_rotation_deg=doc.get("std_rotation_deg"), std_translation_m=doc.get("std_translation_m"),
                   ppre_px=doc.get("ppre_px"), ppre_holdout_px=doc.get("ppre_holdout_px"),
                   starts_run=[s_.get("start") for s_ in diag.get("starts", [])],
                   doubtful=diag.get("doubtful"),
                   elapsed_s=time.perf_counter() - t, cpu_s=time.process_time() - c0)
        if truth is not None:
            e0, e1 = extrinsic_error(X0, truth), extrinsic_error(X, truth)
            rec.update(start_error_deg=e0[0], start_error_m=e0[1], error_deg=e1[0], error_m=e1[1],
                       within_tolerance=bool(e1[0] <= tol_deg and e1[1] <= tol_m))
        trials.append(rec)
    return trials


def summarise(trials: list[dict], *, truth: np.ndarray | None = None, center: np.ndarray | None = None,
              tol_deg: float = 0.2, tol_m: float = 0.02) -> dict:
    """Spread of the converged values (std and max - min per deviation axis, over trials with a
    result) and, with a truth, how many trials ended within ``tol_deg`` / ``tol_m`` of it."""
    done = [t for t in trials if t.get("result") is not None]
    out: dict = {"trials": len(trials), "with_result": len(done),
                 "status_counts": {s: sum(1 for t in trials if t["status"] == s)
                                   for s in sorted({t["status"] for t in trials})}}
    if done:
        dev = np.array([t["result_deviation"] for t in done])
        out["result_deviation_median"] = np.median(dev, axis=0).tolist()
        out["result_deviation_std"] = dev.std(axis=0).tolist()
        out["result_deviation_range"] = (dev.max(axis=0) - dev.min(axis=0)).tolist()
        # spread as distance to the median result
        med = np.median(np.array([t["result"] for t in done]), axis=0)
        U, _, Vt = np.linalg.svd(med[:3, :3])
        med[:3, :3] = U @ Vt
        errs = np.array([extrinsic_error(t["result"], med) for t in done])
        out["max_from_median_deg"] = float(errs[:, 0].max())
        out["max_from_median_m"] = float(errs[:, 1].max())
    runs = [t for t in trials if t.get("starts_run") is not None]
    if runs:
        # starts beyond the first (the motion pivot or the given start, restarts from the best)
        out["trials_with_extra_starts"] = int(sum(1 for t in runs if len(t["starts_run"]) > 1))
        out["trials_with_restarts"] = int(sum(1 for t in runs if any(str(n).startswith("restart")
                                                                     for n in t["starts_run"])))
        out["doubtful"] = int(sum(1 for t in runs if t.get("doubtful")))
    cpu = [t["cpu_s"] for t in trials if t.get("cpu_s") is not None]
    if cpu:
        out["cpu_s_median"] = float(np.median(cpu))
        out["cpu_s_mean"] = float(np.mean(cpu))
    if truth is not None:
        out["tolerance"] = {"rotation_deg": tol_deg, "translation_m": tol_m}
        out["within_tolerance"] = int(sum(1 for t in trials if t.get("within_tolerance")))
        if done:
            out["median_error_deg"] = float(np.median([t["error_deg"] for t in done]))
            out["median_error_m"] = float(np.median([t["error_m"] for t in done]))
            out["max_error_deg"] = float(np.max([t["error_deg"] for t in done]))
            out["max_error_m"] = float(np.max([t["error_m"] for t in done]))
        if center is not None:
            out["truth_deviation"] = deviation(truth, center).tolist()
    return out
