"""The covariance of the extrinsic reported to the user.

Tangent order [rotation(3) rad, translation(3) m], right perturbation ``X * Exp(d)``
(camera frame).  The estimate is

    cov = max(inflation^2 * cov_clustered, cov_marginal) + diag(floor^2)

* ``cov_clustered``: the two-way cluster-robust sandwich estimate, by windows AND by edge
  clusters (Cameron, Gelbach & Miller 2011), :func:`evlcal.factors.graph.clustered_covariance`:
  ``V = V_window + V_edge - V_window&edge``, each term the summed outer products of the
  influences on X of the rows of one cluster (the influence of a whitened row ``(A_r, b_r)``
  is ``[H^-1]_X A_r^T b_r``; negative eigenvalues of V set to 0).  The window term alone
  (the estimate before 2026-12-25) assumes the windows independent; but every window matches
  the SAME static edge points P_e, so an edge point misplaced in the static cloud, or an event
  edge offset that belongs to the physical edge, biases every window that sees it the same way.
  The edge term groups the point-to-edge rows of all windows by their edge cluster and sees
  that.  An edge cluster is the cubic cell of :data:`EDGE_CLUSTER_CELL_M` (0.5 m, lidar0
  frame) an edge point falls in: a stretch of an edge and its neighbours, whose placement
  errors are shared.  Measured (benchmarks/RESULTS.md, "Two-way clustering"): the edge point
  itself (each is matched in only 1.5-3 windows on average), 5 cm to 2 m cells and connected edge
  segments were compared by the likelihood of the fitting set below; 0.5 m cells and 6 cm
  segments tie (log-likelihood 253.9 and 254.0; window only 251.2, the edge point 252.0) and
  cells are the simpler rule;
* ``inflation`` (:data:`CLUSTERED_INFLATION`, a standard-deviation factor): what the two-way
  estimate still misses, fitted against the simulator's truth - a bias common to ALL edge
  clusters, which no cluster statistic can see, but that shrinks with the data as the
  statistics do (so it scales the clustered estimate rather than being a fixed floor).
  The value 1.8 is the maximum-likelihood scale over seeds 0-1 of office and lab (Livox Avia) at
  1 s + 1.5 s and 3 s + 4 s (8 calibrations; 1.82, the method-of-moments value, mean NEES 6,
  is 1.70); the window-clustered estimate alone needed 2.63 on the same calibrations (3.0 when
  it was first fitted, on older code).  Checked on seeds 2-3 (8 calibrations): mean NEES 7.0
  (7.6 while the dark-side gate still used the window estimate), the largest 12.1 (window only
  at 2.6: 7.5, the largest 18.5).  The window scores show no
  correlation between neighbouring windows (lag-1 autocorrelation 0.0-0.14), and one outer-loop
  step re-associating at a perturbed X amplifies errors by only 1.1-2.6 per axis: neither
  explains the rest.  On the 32-ring spinning LiDAR (3 s + 4 s, office and lab seeds 0-1) the
  NEES is 8-42 (8-49 with the dark-side gate on the former estimate; window only at 3.0:
  4-70): their errors lie mostly in rotation about camera x (up to 2.2-6.2 sigma), i.e. a
  bias common to many edge clusters, which no clustering of the edges can see (edge cells of
  0.5-8 m leave it at 2-6 sigma).  It is not the static edge cloud (office 0's spinning edge
  points sit +0.003 +- 0.005 deg off the true edges in elevation, on average); it comes with
  the LiDAR poses: office 0's graph poses are 0.32 deg / 11 mm off the truth (median; Avia
  0.08 deg / 4.5 mm), and with the true poses the true extrinsic fits the events better than
  the estimate (RESULTS, "Tenth session");
* ``max(., marginal)``: never below the graph's marginal, per direction of the marginal's
  eigenbasis;
* ``floor`` (``floor_deg`` / ``floor_m`` per axis): what the outer loop itself does not
  resolve - it stops once a round moves X by less than 0.02 deg / 2 mm, and rounds at the
  last gate jitter by 0.01-0.015 deg / 0.7-1.3 mm (re-association) - so 0.02 deg / 1 mm.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CLUSTERED_INFLATION", "EDGE_CLUSTER_CELL_M", "extrinsic_covariance"]

CLUSTERED_INFLATION = 1.8
"""Standard-deviation factor on the two-way clustered covariance (see the module docstring)."""

EDGE_CLUSTER_CELL_M = 0.5
"""Edge cluster: the cubic cell (m, lidar0 frame) of the edge points whose rows are clustered together."""


def extrinsic_covariance(sol, floor_deg: float, floor_m: float, inflation: float = CLUSTERED_INFLATION
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """``(cov, cov_marginal, cov_clustered, note)`` for the extrinsic of a graph solution
    ``sol`` (:class:`evlcal.factors.graph.GraphSolution`): ``cov`` as in the module docstring.

    ``floor_deg`` / ``floor_m``: 1-sigma of the floor added to every rotation / translation
    axis; ``inflation``: standard-deviation factor on the clustered estimate (1 = none; it
    also scales the marginal when the clustered estimate falls back to it).
    ``cov_clustered`` is returned as estimated (not inflated); ``note`` says why the clustered
    estimate fell back to the marginal ("" if it did not)."""
    from evlcal.factors.graph import clustered_covariance, edge_cluster_labels

    if not np.isfinite(inflation) or inflation <= 0:
        raise ValueError(f"inflation: must be a positive number, got {inflation}")
    cov_marg = np.asarray(sol.covariance, np.float64)
    note = ""
    try:
        cov_cl = clustered_covariance(sol, edge_clusters=lambda P: edge_cluster_labels(P, EDGE_CLUSTER_CELL_M))
    except Exception as exc:  # noqa: BLE001 - report, fall back to the marginal
        cov_cl = cov_marg
        note = f"clustered covariance unavailable ({exc}); marginal used"
    cov = (float(inflation) ** 2) * cov_cl
    # never below the marginal (per direction of the marginal's eigenbasis)
    ev_m, V_m = np.linalg.eigh(cov_marg)
    proj = V_m.T @ cov @ V_m
    if np.any(np.diag(proj) < ev_m):
        cov = cov + V_m @ np.diag(np.maximum(ev_m - np.diag(proj), 0.0)) @ V_m.T
    floor = np.concatenate([np.full(3, np.radians(floor_deg) ** 2), np.full(3, floor_m ** 2)])
    cov = 0.5 * (cov + cov.T) + np.diag(floor)
    return cov, cov_marg, cov_cl, note
