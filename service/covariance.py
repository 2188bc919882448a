"""The covariance of the extrinsic reported to the user.

Tangent order [rotation(3) rad, translation(3) m], right perturbation ``X * Exp(d)``
(camera frame).  The estimate combines, per direction, the largest of the graph's
marginal and the window-clustered sandwich estimate (residuals within a window are
correlated, so the marginal alone is too small), plus a floor for systematic error
(the objective's own bias at the truth) that more data does not shrink.
"""

from __future__ import annotations

import numpy as np

__all__ = ["extrinsic_covariance"]


def extrinsic_covariance(sol, floor_deg: float, floor_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """``(cov, cov_marginal, cov_clustered, note)`` for the extrinsic of a graph solution
    ``sol`` (:class:`evlcal.factors.graph.GraphSolution`); ``floor_deg`` / ``floor_m`` are
    the 1-sigma of the systematic floor added to every rotation / translation axis.
    ``note`` says why the clustered estimate fell back to the marginal ("" if it did not)."""
    from evlcal.factors.graph import clustered_covariance

    cov_marg = np.asarray(sol.covariance, np.float64)
    note = ""
    try:
        cov_cl = clustered_covariance(sol)
    except Exception as exc:  # noqa: BLE001 - report, fall back to the marginal
        cov_cl = cov_marg
        note = f"clustered covariance unavailable ({exc}); marginal used"
    # never below the marginal (per direction of the marginal's eigenbasis)
    ev_m, V_m = np.linalg.eigh(cov_marg)
    cov = cov_cl.copy()
    proj = V_m.T @ cov @ V_m
    if np.any(np.diag(proj) < ev_m):
        cov = cov + V_m @ np.diag(np.maximum(ev_m - np.diag(proj), 0.0)) @ V_m.T
    floor = np.concatenate([np.full(3, np.radians(floor_deg) ** 2), np.full(3, floor_m ** 2)])
    cov = 0.5 * (cov + cov.T) + np.diag(floor)
    return cov, cov_marg, cov_cl, note
