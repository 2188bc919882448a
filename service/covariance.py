"""The covariance of the extrinsic reported to the user.

Tangent order [rotation(3) rad, translation(3) m], right perturbation ``X * Exp(d)``
(camera frame).  The estimate is

    cov = max(inflation^2 * cov_clustered, cov_marginal) + diag(floor^2)

* ``cov_clustered``: the window-clustered sandwich estimate (residuals within a window are
  correlated, so the marginal alone is too small), :func:`evlcal.factors.graph.clustered_covariance`;
* ``inflation`` (:data:`CLUSTERED_INFLATION`, a standard-deviation factor): measured against
  the simulator's truth, the error of X is about 3x the spread the windows show among
  themselves, on short (1 s + 1.5 s) and long (3 s + 4 s) recordings alike: a bias common
  to all windows that no between-window statistic can see, but that shrinks with the data
  as the statistics do (so it scales the clustered estimate rather than being a fixed
  floor).  The window scores show no correlation between neighbouring windows (lag-1
  autocorrelation 0.0-0.14), and one outer-loop step re-associating at a perturbed X
  amplifies errors by only 1.1-2.6 per axis (eigenvalues of its derivative 0.06-0.5, two
  short recordings): neither explains it.
  The value 3.0 is the maximum-likelihood scale over seeds 0-1 of office and lab at both
  lengths (8 calibrations; the method-of-moments value, mean NEES 6, is 2.9), checked on
  seeds 2-3 (benchmarks/RESULTS.md);
* ``max(., marginal)``: never below the graph's marginal, per direction of the marginal's
  eigenbasis;
* ``floor`` (``floor_deg`` / ``floor_m`` per axis): what the outer loop itself does not
  resolve - it stops once a round moves X by less than 0.02 deg / 2 mm, and rounds at the
  last gate jitter by 0.01-0.015 deg / 0.7-1.3 mm (re-association) - so 0.02 deg / 1 mm.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CLUSTERED_INFLATION", "extrinsic_covariance"]

CLUSTERED_INFLATION = 3.0
"""Standard-deviation factor on the window-clustered covariance (see the module docstring)."""


def extrinsic_covariance(sol, floor_deg: float, floor_m: float, inflation: float = CLUSTERED_INFLATION
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """``(cov, cov_marginal, cov_clustered, note)`` for the extrinsic of a graph solution
    ``sol`` (:class:`evlcal.factors.graph.GraphSolution`): ``cov`` as in the module docstring.

    ``floor_deg`` / ``floor_m``: 1-sigma of the floor added to every rotation / translation
    axis; ``inflation``: standard-deviation factor on the clustered estimate (1 = none; it
    also scales the marginal when the clustered estimate falls back to it).
    ``cov_clustered`` is returned as estimated (not inflated); ``note`` says why the clustered
    estimate fell back to the marginal ("" if it did not)."""
    from evlcal.factors.graph import clustered_covariance

    if not np.isfinite(inflation) or inflation <= 0:
        raise ValueError(f"inflation: must be a positive number, got {inflation}")
    cov_marg = np.asarray(sol.covariance, np.float64)
    note = ""
    try:
        cov_cl = clustered_covariance(sol)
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
