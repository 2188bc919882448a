"""Motion stage, LiDAR side: deskew scans with the camera's rotation and register them
to the static cloud by Generalized-ICP (paper III-D, Eq. 5).

Frames and units
----------------
* ``lidar0``: the LiDAR frame during the static stage (the static cloud P_s lives there).
* ``lidark``: the LiDAR frame at an event-window centre ``t_k``.
* ``X = T_lidar_camera`` (4x4): maps camera points into the LiDAR frame.
* ``omega`` (rad/s): the camera's angular velocity in the camera (body) frame, the
  convention of :mod:`evlcal.service.cmax`: a static point's camera coordinates obey
  ``X_c(t_k) = Exp(omega (t_j - t_k)) X_c(t_j)``.
* The registered pose is ``T_lidar0_lidark`` (4x4): the LiDAR at ``t_k`` in the static
  frame; its 6x6 information matrix is in GTSAM's tangent order [rotation, translation]
  with right perturbation (``T * Exp(d)``), ready for a ``PriorFactorPose3``.

Deskew (Eq. 5): over a window the camera rotates by ``Exp(omega dt)``; carried into the
LiDAR by the extrinsic, ``T_lidark_lidarj = X Exp(omega (t_j - t_k)) X^-1``, so a point
measured at its own time ``t_j`` is moved to ``t_k`` by that transform.  With the
extrinsic's lever arm this is a rotation about the camera centre, not about the LiDAR.

Window rule: the points whose own time lies in ``[t_k - h, t_k + h)`` with ``h`` the
event window's half width; when those are fewer than ``min_points`` the half width
grows (doubling) up to ``max_half_window_ns``, still centred on ``t_k`` and deskewed
along the same rotation track (the deskew-error term below grows with the time offsets,
so a widened window is trusted less).

Registration: GICP with the wide gate ``max_correspondence_m`` (0.3 m, the basin), then
again with ``refine_correspondence_m`` (0.1 m).  Points the map does not explain (parts
of the room the static stage did not see, edges, mixed returns) otherwise pull the pose:
with a perfect deskew (true per-point poses) the error fell from 0.045 deg / 5.0 mm to
0.021 deg / 2.2 mm median (simulator, office seed 0, 28 windows).

Backends: small_gicp (default when installed; see benchmarks/RESULTS.md for the times)
and open3d's ``registration_generalized_icp``.  Both see the same preprocessed data.

Honest information
------------------
The first model (point-to-plane Fisher information of one scan, residuals independent)
was ~20x overconfident: NEES ``e^T Info e`` mean 119 for 6 DoF on the simulator (office
seed 0, true omega every 20 ms, true extrinsic).  Measured causes, each isolated:

* outliers the map cannot explain (above): with a perfect deskew NEES 80 -> 24;
* the static map's own error: it is common to all residuals of a surface patch and the
  pose absorbs it, so the residuals cannot show it.  Monte Carlo on a noise-free
  recording of the same geometry with 2 cm range noise added: a clean map gives NEES 5.3
  (the independent-residual model is right for scan noise), one noisy map realisation
  NEES 26 and 2.6 mm instead of 1.0 mm.  Map density is not the lever: a 4 s static
  stage (4x the points) was no better.  A cluster-robust sandwich (0.5 m cells) sees
  only part of it (NEES 24 -> 19); the **map term** of :func:`scan_covariance` models it
  (``map_sigma_m`` per 0.5 m cell);
* the window widening rule played no part: no window was widened (a 100 ms Avia window
  holds ~19-24 k points, ``min_points`` is 2000);
* the map's discretisation (5 cm voxels) is negligible: noise-free recording, perfect
  deskew: 0.001 deg / 0.08 mm;
* the deskew model itself: rotation about the camera centre, but the simulated hand-held
  rig turns about a point 3-8 cm away (the real one too, somewhere): noise-free recording,
  deskew along the true-omega track, 0.029 deg / 1.7 mm.  Plus the angular-velocity
  error of the track (linear interpolation between 50 ms CMax windows was 0.066 rad/s RMS
  off, the cubic spline 0.028), the track's ends where it is held constant, and gaps left
  by windows whose contrast maximisation failed (:meth:`RotationTrack.unsupported_s`).
  The **deskew term** of :func:`deskew_covariance` models these;
* the scale, set on seeds 2 and 3 (the tests' path: detected static stage, CMax track,
  chained windows, true extrinsic; 57 windows; NOT the test recordings): first
  ``map_sigma_m`` 2.5 mm gave NEES 6.4 / 9.9 and 3 mm 5.4 / 8.3, so 3 mm; then with the
  gap term and the grid fix the pooled NEES was 6.54 without inflation, so
  ``covariance_inflation`` = 1.1 for what is left.  Held out (the tests, seeds 0 and 1,
  55 windows): NEES mean 6.35 and 6.66 (raw 6.98 / 7.33, median 6.0 / 5.4).  Only the
  total is calibrated: per axis ``e_i^2 / var_i`` still ranges 0.1 (roll) to 2-3
  (translation along the view axis), so do not trust single components to better than
  ~2x.  With an extrinsic 3 deg / 0.2 m off the covariance does not know it: NEES 10-24.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import RegistrationError
from .recording import LidarPoints, Recording

__all__ = [
    "RegistrationConfig",
    "StaticMap",
    "LidarPose",
    "so3_exp",
    "RotationTrack",
    "deskew",
    "LidarWindows",
    "window_points",
    "register_scan",
    "localise_window",
    "localise_windows",
    "shift_for_deskew",
    "map_points",
    "share_map",
    "scan_covariance",
    "deskew_covariance",
    "cov_max",
]


@dataclass
class RegistrationConfig:
    """Parameters of deskew + GICP.  Distances in metres, times in ns."""

    backend: str = "auto"  # "auto" | "small_gicp" | "open3d"
    registration_type: str = "GICP"  # small_gicp: "GICP" | "PLANE_ICP" | "VGICP" | "ICP"
    map_voxel_m: float = 0.05
    scan_voxel_m: float = 0.05
    num_neighbors: int = 20  # the point covariances of the map and of the scans
    max_correspondence_m: float = 0.3
    max_iterations: int = 40
    refine_correspondence_m: tuple = (0.1,)  # then GICP again with these gates (outlier rejection)
    # the registration of those narrow-gate passes: None = registration_type; "VGICP": small_gicp's
    # voxelised GICP against the map's Gaussian voxels of vgicp_voxel_m (the map's points with their
    # covariances, per voxel), the start being within the gate (small_gicp backend only; open3d keeps
    # GICP).  The calibrator uses it: see benchmarks/RESULTS.md, "issue 7, fifth pass"
    refine_registration_type: str | None = None
    vgicp_voxel_m: float = 0.05
    # the same for the wide-gate pass (the basin): "VGICP" against Gaussian voxels of wide_vgicp_voxel_m
    wide_registration_type: str | None = None
    wide_vgicp_voxel_m: float = 0.3
    # convergence: small_gicp's defaults (0.1 deg, 1 mm) stop far above the noise floor; 1e-4 rad / 0.3 mm
    # moved the poses up to 2.7 mm.  4e-5 rad / 0.2 mm: the refine pass's VGICP steps shrink ~0.65x per
    # iteration, so it stops ~0.4 mm short of where 2e-5 / 0.1 mm stops, well inside the poses' ~2 mm
    # error (office 3 s + 4 s at the true extrinsic: 6.2 -> 4.8 iterations, 0.0242 deg / 1.86 mm -> 0.0245 /
    # 1.70 mm median against the truth); 12 Avia recordings level (RESULTS, "Tenth session")
    rotation_epsilon_rad: float = 4e-5
    translation_epsilon_m: float = 2e-4
    min_points: int = 2000
    max_half_window_ns: int = 100_000_000
    # failure detection
    min_fitness: float = 0.6  # fraction of scan points with a map correspondence
    max_rmse_m: float = 0.1  # RMS point-to-map distance of the inliers
    min_information_ratio: float = 1e-3  # smallest / largest eigenvalue, rotation scaled to metres at the scan's RMS range
    max_jump_deg: float = 10.0  # from the initial guess
    max_jump_m: float = 0.5
    # honest covariance (see the module doc for how each number was measured)
    information_cell_m: float = 0.5  # cluster size of the sandwich covariance and of the map term
    map_sigma_m: float = 0.003  # map term: common surface error of a cell of the static map
    omega_rel_sigma: float = 0.01  # deskew term: angular-velocity error, relative
    omega_abs_sigma: float = 0.02  # rad/s
    deskew_lever_m: float = 0.05  # unmodelled LiDAR velocity per rad/s (rotation centre off the camera centre)
    deskew_velocity_mps: float = 0.02  # and a floor (m/s)
    omega_accel_sigma: float = 20.0  # rad/s^2, angular acceleration where the track extrapolates
    covariance_inflation: float = 1.1  # what the terms above leave (seeds 2-3 of the simulator)
    num_threads: int = 1


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, vectorised: rotation vectors (N,3) -> rotation matrices (N,3,3)."""
    w = np.asarray(w, np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-9
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _so3_log(R: np.ndarray) -> np.ndarray:
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return 0.5 * v
    return th / (2.0 * np.sin(th)) * v


class RotationTrack:
    """The camera's rotation over time from angular-velocity samples (camera body frame).

    ``times_ns`` (S,) sorted sample times, ``omegas`` (S,3) rad/s; between samples the
    angular velocity is interpolated by a natural cubic spline (``interpolation="cubic"``,
    the default; ``"linear"`` for straight segments), held constant outside, and
    integrated on a grid of ``step_ns``.  Measured on the simulator (office, seed 0,
    true omega sampled at the 50 ms CMax window centres): linear interpolation is off by
    0.057 rad/s RMS (0.19 max) between samples, the spline by 0.0045 (0.023 max); from the
    CMax estimates themselves 0.066 vs 0.028 rad/s RMS.  :meth:`relative` gives ``R_camk_camt`` for any times, the
    rotation with ``X_c(t_k) = R_camk_camt X_c(t)`` for a static point - for a constant
    omega exactly ``Exp(omega (t - t_k))``, the paper's Eq. 2/5.
    """

    def __init__(self, times_ns, omegas, step_ns: int = 1_000_000, interpolation: str = "cubic"):
        self.times_ns = np.asarray(times_ns, np.int64).reshape(-1)
        self.omegas = np.asarray(omegas, np.float64).reshape(-1, 3)
        if self.times_ns.size == 0 or self.times_ns.size != self.omegas.shape[0]:
            raise RegistrationError(f"rotation track needs matching times and omegas, got {self.times_ns.size} "
                                    f"times and {self.omegas.shape[0]} omegas")
        if np.any(np.diff(self.times_ns) <= 0):
            raise RegistrationError("rotation track times must be strictly increasing")
        if not np.all(np.isfinite(self.omegas)):
            raise RegistrationError("rotation track omegas must be finite")
        if interpolation not in ("cubic", "linear"):
            raise RegistrationError(f"rotation track interpolation {interpolation!r} is not one of cubic, linear")
        self.interpolation = interpolation
        self.step_ns = int(step_ns)
        self._grid_t0: int | None = None
        self._grid_R: np.ndarray | None = None
        self._m = self._spline_moments() if interpolation == "cubic" and self.times_ns.size >= 3 else None

    def _spline_moments(self) -> np.ndarray:
        """Second derivatives (S,3) of the natural cubic spline through the samples
        (tridiagonal system, Thomas algorithm: a loop over samples, never over points)."""
        x = (self.times_ns - self.times_ns[0]).astype(np.float64) * 1e-9
        y = self.omegas
        h = np.diff(x)
        S = x.size
        rhs = 6.0 * ((y[2:] - y[1:-1]) / h[1:, None] - (y[1:-1] - y[:-2]) / h[:-1, None])  # (S-2,3)
        diag = 2.0 * (h[:-1] + h[1:])
        off = h[1:-1]
        c = np.empty(S - 2)
        d = np.empty((S - 2, 3))
        c[0] = off[0] / diag[0] if S > 3 else 0.0
        d[0] = rhs[0] / diag[0]
        for i in range(1, S - 2):
            den = diag[i] - off[i - 1] * c[i - 1]
            c[i] = off[i] / den if i < S - 3 else 0.0
            d[i] = (rhs[i] - off[i - 1] * d[i - 1]) / den
        m = np.zeros((S, 3))
        m[S - 2] = d[S - 3]
        for i in range(S - 4, -1, -1):
            m[i + 1] = d[i] - c[i] * m[i + 2]
        return m

    @classmethod
    def constant(cls, t_ns: int, omega) -> "RotationTrack":
        return cls([int(t_ns)], [np.asarray(omega, np.float64)])

    def omega_at(self, t_ns) -> np.ndarray:
        """Angular velocity (N,3) rad/s at ``t_ns`` (camera frame)."""
        t = ((np.asarray(t_ns, np.int64).reshape(-1) - self.times_ns[0]).astype(np.float64)) * 1e-9
        x = (self.times_ns - self.times_ns[0]).astype(np.float64) * 1e-9
        if self._m is None:
            return np.stack([np.interp(t, x, self.omegas[:, i]) for i in range(3)], axis=1)
        tc = np.clip(t, x[0], x[-1])
        i = np.clip(np.searchsorted(x, tc, side="right") - 1, 0, x.size - 2)
        h = (x[i + 1] - x[i])[:, None]
        a = (x[i + 1][:, None] - tc[:, None]) / h
        b = 1.0 - a
        y, m = self.omegas, self._m
        return a * y[i] + b * y[i + 1] + ((a ** 3 - a) * m[i] + (b ** 3 - b) * m[i + 1]) * h * h / 6.0

    def unsupported_s(self, t_ns) -> np.ndarray:
        """Seconds (N,) each time is not pinned down by the samples: outside them (held
        constant) the distance to the end sample; inside a gap left by a missing window the
        distance to the nearest sample beyond half the track's median spacing; else 0."""
        t = np.asarray(t_ns, np.int64).reshape(-1)
        ts = self.times_ns
        if ts.size < 2:
            return np.zeros(t.size)
        half = 0.5 * float(np.median(np.diff(ts)))
        j = np.clip(np.searchsorted(ts, t), 1, ts.size - 1)
        d = np.minimum(np.abs(t - ts[j - 1]), np.abs(ts[j] - t)).astype(np.float64)
        gap = np.maximum(d - half, 0.0)
        outside = np.maximum(np.maximum(ts[0] - t, t - ts[-1]), 0).astype(np.float64)
        return np.where(outside > 0, outside, gap) * 1e-9

    def _ensure_grid(self, t_lo: int, t_hi: int) -> None:
        if self._grid_t0 is not None and t_lo >= self._grid_t0 and \
                t_hi <= self._grid_t0 + (self._grid_R.shape[0] - 1) * self.step_ns:
            return
        lo = min(t_lo, int(self.times_ns[0])) - self.step_ns
        hi = max(t_hi, int(self.times_ns[-1])) + self.step_ns
        if self._grid_t0 is not None:  # only ever grow the grid
            lo = min(lo, self._grid_t0)
            hi = max(hi, self._grid_t0 + (self._grid_R.shape[0] - 1) * self.step_ns)
        n = int((hi - lo) // self.step_ns) + 2
        tg = lo + self.step_ns * np.arange(n, dtype=np.int64)
        mid = self.omega_at(tg[:-1] + self.step_ns // 2) * (self.step_ns * 1e-9)  # midpoint rule
        steps = so3_exp(mid)
        R = np.empty((n, 3, 3))
        R[0] = np.eye(3)
        for i in range(n - 1):  # a loop over grid steps (ms), never over points
            R[i + 1] = R[i] @ steps[i]
        self._grid_t0, self._grid_R = lo, R

    def absolute(self, t_ns) -> np.ndarray:
        """``R_grid0_camt`` (N,3,3): rotation from the grid origin, interpolated by one Exp."""
        t = np.asarray(t_ns, np.int64).reshape(-1)
        if self.times_ns.size == 1:  # constant omega: exact closed form
            return so3_exp(((t - self.times_ns[0]).astype(np.float64) * 1e-9)[:, None] * self.omegas[0][None])
        self._ensure_grid(int(t.min()), int(t.max()))
        i = np.clip((t - self._grid_t0) // self.step_ns, 0, self._grid_R.shape[0] - 2)
        ti = self._grid_t0 + i * self.step_ns
        frac = so3_exp(self.omega_at(ti + (t - ti) // 2) * ((t - ti).astype(np.float64) * 1e-9)[:, None])
        return self._grid_R[i] @ frac

    def relative(self, t_k: int, t_ns) -> np.ndarray:
        """``R_camk_camt`` (N,3,3) for each time in ``t_ns``."""
        t = np.asarray(t_ns, np.int64).reshape(-1)
        if self.times_ns.size > 1 and t.size:
            # one grid for both ends: a grid rebuilt between the two lookups has another origin
            self._ensure_grid(int(min(t_k, t.min())), int(max(t_k, t.max())))
        Rk = self.absolute(np.array([t_k]))[0]
        return Rk.T[None] @ self.absolute(t)

    def rotate_relative(self, t_k: int, t_ns, vectors: np.ndarray) -> np.ndarray:
        """``R_camk_camt u`` (N,3) for each time in ``t_ns`` and vector (row) of ``vectors``:
        :meth:`relative` applied to vectors without forming N rotation matrices (the same
        rotations to rounding; along a track of several samples the grid path of the deskew,
        :func:`_deskew_on_grid` with the identity for the extrinsic)."""
        t = np.asarray(t_ns, np.int64).reshape(-1)
        u = np.asarray(vectors, np.float64).reshape(-1, 3)
        if self.times_ns.size == 1 or t.size == 0:
            return np.einsum("nij,nj->ni", self.relative(t_k, t), u)
        return _deskew_on_grid(self, int(t_k), t, u, np.eye(3), np.zeros(3))


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N,3) arrays (np.cross is several times slower)."""
    out = np.empty_like(b)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def deskew(points: LidarPoints, t_k: int, omega, T_lidar_camera: np.ndarray) -> np.ndarray:
    """Move every point to the window time ``t_k`` (Eq. 5); returns (N,3) float64 in ``lidark``.

    ``omega`` is the window's constant angular velocity (3,) (the paper's model) or a
    :class:`RotationTrack` (angular velocity varying over the window).  With
    ``R_camk_camj`` the camera rotation from the point's time to ``t_k``:
    ``p_k = X R_camk_camj X^-1 p_j = R_X R_camk_camj R_X^T (p_j - t_X) + t_X``.
    """
    X = np.asarray(T_lidar_camera, np.float64)
    R_x, t_x = X[:3, :3], X[:3, 3]
    track = omega if isinstance(omega, RotationTrack) else RotationTrack.constant(t_k, omega)
    if track.times_ns.size > 1 and len(points):
        return _deskew_on_grid(track, int(t_k), points.t, points.xyz, R_x, t_x)
    q = (points.xyz.astype(np.float64) - t_x) @ R_x  # rows: R_X^T (p_j - t_X)
    return track.rotate_relative(int(t_k), points.t, q) @ R_x.T + t_x


def _deskew_on_grid(track: RotationTrack, t_k: int, t: np.ndarray, xyz: np.ndarray, R_x: np.ndarray,
                    t_x: np.ndarray) -> np.ndarray:
    """:func:`deskew` along a track of >= 2 samples: ``R_X R_camk_camt R_X^T (p - t_X) + t_X``
    (N,3) for the points ``xyz`` (N,3, ``lidar`` at their times ``t`` ns).  The rotation from
    ``t`` to ``t_k`` is the track's grid rotation to the start of ``t``'s 1 ms step (as
    :meth:`RotationTrack.absolute`) times ``Exp(phi)`` for the rest of the step, ``phi`` from
    the angular velocity at the middle of that rest - linear within the step between the
    spline's values at its ends (off by ~omega'' step^2 / 8: 1e-7 rad of rotation at
    1000 rad/s^3), evaluated per grid step touched, not per point - and both are carried into
    the LiDAR frame once per grid step instead of per point: ``R_X Exp(phi) R_X^T = Exp(R_X phi)``.
    The step fraction ``Exp(phi) w`` is Rodrigues' formula with its coefficients' series to
    ``|phi|^4`` (``|phi|`` = |omega| x at most one 1 ms step: 3e-3 rad at 3 rad/s, where the
    series' error is ~1e-14 relative), the closed form above 0.02 rad.  Arrays of coordinates
    rather than of points (rows x, y, z), and the
    per-step values spread by ``np.repeat`` when the times are sorted (a LiDAR window's are).
    At ~2.3 ms a window of 24 k points (office 3 s + 4 s; per-point Rodrigues on rows took ~4.9).
    :meth:`RotationTrack.rotate_relative` is this with ``R_X = I``, ``t_X = 0``."""
    n = t.size
    track._ensure_grid(int(min(t_k, t.min())), int(max(t_k, t.max())))
    Rk = track.absolute(np.array([t_k]))[0]
    st = track.step_ns
    i = np.clip((t - track._grid_t0) // st, 0, track._grid_R.shape[0] - 2)
    i0, i1 = int(i.min()), int(i.max())
    j = i - i0
    d = (t - (track._grid_t0 + i * st)).astype(np.float64) * 1e-9  # s into the step
    ends = track.omega_at(track._grid_t0 + st * np.arange(i0, i1 + 2, dtype=np.int64))
    slope = np.diff(ends, axis=0) * (0.5 / (st * 1e-9))  # as rotate_relative: omega at the middle of [t_i, t]
    A = R_x[None] @ (Rk.T[None] @ track._grid_R[i0:i1 + 1]) @ R_x.T[None]  # LiDAR rotation per grid step
    # per grid step (columns): the angular velocity at its start and its slope, in the LiDAR frame, and A
    G = np.concatenate([R_x @ ends[:-1].T, R_x @ slope.T, A.reshape(-1, 9).T], axis=0)
    if n > 1 and np.all(j[1:] >= j[:-1]):
        P = np.repeat(G, np.bincount(j, minlength=G.shape[1]), axis=1)
    else:
        P = np.take(G, j, axis=1)
    w = xyz.T.astype(np.float64)
    w -= np.asarray(t_x, np.float64)[:, None]
    phi = P[3:6] * d
    phi += P[0:3]
    phi *= d
    px, py, pz = phi
    wx, wy, wz = w
    th2 = px * px + py * py + pz * pz
    if float(th2.max()) < 4e-4:
        a = 1.0 - th2 * (1.0 / 6.0 - th2 / 120.0)
        b = 0.5 - th2 * (1.0 / 24.0 - th2 / 720.0)
    else:
        small = th2 < 1e-12
        th = np.sqrt(np.where(small, 1.0, th2))
        a = np.where(small, 1.0, np.sin(th) / th)
        b = np.where(small, 0.5, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    cx = py * wz - pz * wy  # phi x w
    cy = pz * wx - px * wz
    cz = px * wy - py * wx
    vx = wx + a * cx + b * (py * cz - pz * cy)  # + b phi x (phi x w)
    vy = wy + a * cy + b * (pz * cx - px * cz)
    vz = wz + a * cz + b * (px * cy - py * cx)
    out = np.empty((n, 3))
    for r in range(3):
        out[:, r] = P[6 + 3 * r] * vx + P[7 + 3 * r] * vy + P[8 + 3 * r] * vz + t_x[r]
    return out


class LidarWindows:
    """A recording's window points (:func:`window_points`), each window read once.

    Every deskew/GICP pass of a calibration (the rough one, the refine, the first-order shifts, the
    restarts; and every trial of a robustness run) reads the same windows: office 3 s + 4 s from a
    native file, 60 windows, 0.12 s per pass.  Pass it wherever a recording is taken for the windows
    (:func:`localise_windows`, :func:`shift_for_deskew`).  The points are kept in memory (~0.6 MB a
    24 k-point window) and shared, so callers must not write into them (none here does)."""

    def __init__(self, recording: Recording):
        from .io.native import native_path

        self.recording = recording
        self.path = native_path(recording)  # a helper reads the windows from this file itself
        self._memo: dict = {}

    def window_points(self, t_k: int, half_window_ns: int, config: RegistrationConfig) -> tuple[LidarPoints, int]:
        key = (int(t_k), int(half_window_ns), int(config.max_half_window_ns), int(config.min_points))
        got = self._memo.get(key)
        if got is None:
            got = self._memo[key] = window_points(self.recording, t_k, half_window_ns, config)
        return got


def window_points(recording: Recording | LidarWindows, t_k: int, half_window_ns: int, config: RegistrationConfig
                  ) -> tuple[LidarPoints, int]:
    """Finite points of ``[t_k - h, t_k + h)``, widening ``h`` (doubling) up to
    ``config.max_half_window_ns`` until ``config.min_points`` are found.  Returns (points, h used)."""
    if isinstance(recording, LidarWindows):
        return recording.window_points(t_k, half_window_ns, config)
    h = int(max(1, half_window_ns))
    while True:
        pts = recording.points(t_k - h, t_k + h)
        fin = pts.finite()
        if not fin.all():  # a copy only when some point is not finite
            pts = pts[fin]
        if len(pts) >= config.min_points or h >= config.max_half_window_ns:
            return pts, h
        h = min(2 * h, int(config.max_half_window_ns))


def _backend(config: RegistrationConfig) -> str:
    if config.backend in ("small_gicp", "open3d"):
        return config.backend
    if config.backend != "auto":
        raise RegistrationError(f"registration backend {config.backend!r} is not one of auto, small_gicp, open3d")
    try:
        import small_gicp  # noqa: F401
        return "small_gicp"
    except ImportError:
        return "open3d"


class StaticMap:
    """The static cloud P_s, preprocessed ONCE for registration (voxel downsampling,
    per-point covariances, kd-tree).  ``xyz`` (N,3) metres in ``lidar0``."""

    def __init__(self, xyz: np.ndarray, config: RegistrationConfig | None = None):
        self.config = config or RegistrationConfig()
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        if xyz.shape[0] < 100:
            raise RegistrationError(f"static cloud has only {xyz.shape[0]} finite points; registration needs a dense map")
        self.backend = _backend(self.config)
        self._xyz = xyz  # what a helper process rebuilds the same map from (localise_windows)
        self._token = None
        if self.backend == "small_gicp":
            import small_gicp

            self._cloud, self._tree = small_gicp.preprocess_points(
                xyz, downsampling_resolution=self.config.map_voxel_m, num_neighbors=self.config.num_neighbors,
                num_threads=self.config.num_threads)
            self.size = self._cloud.size()
            self._voxels = self._wide_voxels = None
            if self.config.refine_registration_type == "VGICP":
                self._voxels = small_gicp.GaussianVoxelMap(float(self.config.vgicp_voxel_m))
                self._voxels.insert(self._cloud)
            if self.config.wide_registration_type == "VGICP":
                self._wide_voxels = small_gicp.GaussianVoxelMap(float(self.config.wide_vgicp_voxel_m))
                self._wide_voxels.insert(self._cloud)
        else:
            import open3d as o3d

            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
            pc = pc.voxel_down_sample(self.config.map_voxel_m)
            pc.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(self.config.num_neighbors))
            self._cloud = pc
            self.size = len(pc.points)


@dataclass
class LidarPose:
    """Result of localising one window: ``T_lidar0_lidark`` with its information.

    ``information`` is 6x6 in [rot, trans], right perturbation; ``ok`` is False when the
    registration was judged failed (``reason`` says why) - then do not use the pose.
    """

    t_k: int
    T_lidar0_lidark: np.ndarray
    information: np.ndarray
    ok: bool
    reason: str = ""
    fitness: float = 0.0
    rmse_m: float = float("nan")
    num_points: int = 0
    half_window_ns: int = 0
    diagnostics: dict = field(default_factory=dict)
    covariance: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {"t_ns": int(self.t_k), "T_lidar0_lidark": self.T_lidar0_lidark.tolist(),
                "information": self.information.tolist(), "ok": bool(self.ok), "reason": self.reason,
                "fitness": float(self.fitness), "rmse_m": float(self.rmse_m), "num_points": int(self.num_points),
                "half_window_ns": int(self.half_window_ns)}


def _map_arrays(map_: StaticMap) -> tuple[np.ndarray, np.ndarray]:
    """Downsampled map points (M,3) and unit normals (M,3), whatever the backend (small_gicp: copied
    out of the cloud once per map and kept, read-only: 2 copies of (M,4) per window otherwise)."""
    if map_.backend == "small_gicp":
        arrays = getattr(map_, "_arrays", None)
        if arrays is None:
            arrays = tuple(np.ascontiguousarray(np.asarray(a)[:, :3]) for a in (map_._cloud.points(),
                                                                            map_._cloud.normals()))
            for a in arrays:
                a.setflags(write=False)
            map_._arrays = arrays
        return arrays
    pc = map_._cloud
    if not pc.has_normals():
        import open3d as o3d

        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(map_.config.num_neighbors))
    return np.asarray(pc.points), np.asarray(pc.normals)


def map_points(map_: StaticMap) -> np.ndarray:
    """The map's voxel-downsampled points (M,3) float64, ``lidar0`` frame."""
    return np.array(_map_arrays(map_)[0], np.float64)  # a copy: the kept one is read-only


def _nearest(map_: StaticMap, xyz_in_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of and distance to the nearest downsampled map point for each point."""
    if map_.backend == "small_gicp":
        idx, sq = map_._tree.batch_nearest_neighbor_search(np.ascontiguousarray(xyz_in_map),
                                                            num_threads=map_.config.num_threads)
        return np.asarray(idx, np.int64).reshape(-1), np.sqrt(np.asarray(sq, np.float64).reshape(-1))
    import open3d as o3d

    if getattr(map_, "_nns", None) is None:
        map_._nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.asarray(map_._cloud.points)))
        map_._nns.knn_index()
    idx, sq = map_._nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(xyz_in_map)), 1)
    return idx.numpy().reshape(-1).astype(np.int64), np.sqrt(sq.numpy().reshape(-1).astype(np.float64))


def _plane_terms(src_xyz: np.ndarray, T: np.ndarray, map_xyz: np.ndarray, map_normals: np.ndarray,
                 idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point-to-plane residuals ``r_i = n_i . (T p_i - q_i)`` (m), their Jacobians (N,6) in
    [rot, trans] with right perturbation, and the map points ``q_i`` (N,3)."""
    q = map_xyz[idx]
    n = map_normals[idx]
    R, t = T[:3, :3], T[:3, 3]
    r = np.einsum("ij,ij->i", n, src_xyz @ R.T + t - q)
    # T Exp([w, v]) p = R (p + w x p + v) + t  ->  dr/dw = (R^T n) x p ... = -(n^T R [p]x), dr/dv = n^T R
    nr = n @ R  # rows: (R^T n_i)^T
    return r, np.concatenate([_cross_rows(src_xyz, nr), nr], axis=1), q


def point_to_plane_information(src_xyz: np.ndarray, T: np.ndarray, map_xyz: np.ndarray, map_normals: np.ndarray,
                               idx: np.ndarray, inlier: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Fisher information (6x6, [rot, trans], right perturbation) of the pose ``T`` from the
    point-to-plane residuals ``r_i = n_i . (T p_i - q_i)`` of the inlier correspondences,
    with the residual variance estimated from the same residuals, as if every residual were
    independent.  Returns (info, sigma^2, n)."""
    r, J, _ = _plane_terms(src_xyz[inlier], T, map_xyz, map_normals, idx[inlier])
    m = r.shape[0]
    sigma2 = float(np.sum(r * r) / max(1, m - 6))
    info = (J.T @ J) / max(sigma2, 1e-12)
    return 0.5 * (info + info.T), sigma2, m


def _sym(A: np.ndarray) -> np.ndarray:
    return 0.5 * (A + A.T)


def cov_max(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The smallest covariance that is at least ``A`` and at least ``B`` along ``B``'s
    eigen-directions after whitening by ``A`` (``A`` positive definite): in the basis where
    ``A = I``, eigenvalues of ``B`` below 1 are raised to 1."""
    w, V = np.linalg.eigh(_sym(A))
    w = np.maximum(w, 1e-30)
    S = V * np.sqrt(w)  # A = S S^T
    Si = (V / np.sqrt(w)).T
    lam, U = np.linalg.eigh(_sym(Si @ B @ Si.T))
    return _sym(S @ (U * np.maximum(lam, 1.0)) @ U.T @ S.T)


def _cell_labels(q: np.ndarray, cell_m: float) -> tuple[np.ndarray, int]:
    """Cluster label (N,) of each point ``q`` (N,3, metres) by cubic cell of ``cell_m``, labels
    0..G-1 in the order of the cells' linear index; returns (labels, G).  A dense count over the
    cells' bounding box (no sort) when it is small, else ``np.unique``: the same partition."""
    if q.shape[0] == 0:
        return np.zeros(0, np.int64), 0
    c = np.clip(np.floor(q / cell_m).astype(np.int64) + (1 << 20), 0, (1 << 21) - 1)  # +-2^20 cells per axis
    lo = c.min(axis=0)
    c -= lo
    ext = c.max(axis=0) + 1
    cells = int(ext[0]) * int(ext[1]) * int(ext[2])
    if cells <= 4 * q.shape[0] + 100_000:
        lin = (c[:, 2] * ext[1] + c[:, 1]) * ext[0] + c[:, 0]
        used = np.bincount(lin, minlength=cells) > 0
        remap = np.cumsum(used) - 1
        return remap[lin], int(remap[-1]) + 1
    _, g = np.unique((c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2], return_inverse=True)
    g = g.reshape(-1)
    return g, int(g.max()) + 1


def _label_sums(g: np.ndarray, G: int, V: np.ndarray) -> np.ndarray:
    """Row sums of ``V`` (N,k) per label ``g`` (N,) in 0..G-1: (max(G,1), k), each sum in the
    rows' order (as ``np.add.at``), by one ``np.bincount`` per column."""
    out = np.zeros((max(G, 1), V.shape[1]))
    for k in range(V.shape[1]):
        out[:G, k] = np.bincount(g, weights=V[:, k], minlength=G)
    return out


def scan_covariance(src_xyz: np.ndarray, T: np.ndarray, map_xyz: np.ndarray, map_normals: np.ndarray,
                    idx: np.ndarray, cell_m: float, map_sigma_m: float = 0.0) -> tuple[np.ndarray, dict]:
    """Covariance (6x6, [rot, trans], right perturbation) of the pose from the point-to-plane
    residuals of the correspondences ``src_xyz[i] -> map[idx[i]]``.

    Residuals of neighbouring points are not independent (the same map surface, its normal,
    voxel centroid and any left-over distortion are shared), so the covariance is the
    cluster-robust sandwich ``B^-1 (sum_c s_c s_c^T) B^-1`` with ``B = J^T J`` and
    ``s_c = sum_{i in c} J_i^T r_i`` over cubic cells of ``cell_m`` (map frame), with the
    small-sample factor ``G/(G-1) (n-1)/(n-6)``; it is never smaller than the independent-
    residual covariance ``sigma^2 B^-1``.

    Map term: an error of the static map that is common to a cell (its surface offset along
    the normal by ``delta_c ~ N(0, map_sigma_m^2)``: voxel centroids and normals of the noisy
    static stage) moves every residual of the cell together; the pose absorbs it, so the
    residuals cannot show it.  It adds ``map_sigma_m^2 B^-1 (sum_c g_c g_c^T) B^-1`` with
    ``g_c = sum_{i in c} J_i``, a term that does not shrink with more scan points.
    Returns (covariance, diagnostics)."""
    r, J, q = _plane_terms(src_xyz, T, map_xyz, map_normals, idx)
    m = r.shape[0]
    B = J.T @ J
    Bi = np.linalg.inv(_sym(B) + 1e-12 * np.trace(B) * np.eye(6))
    sigma2 = float(np.sum(r * r) / max(1, m - 6))
    cov_iid = sigma2 * Bi
    g, G = _cell_labels(q, cell_m)
    S = _label_sums(g, G, J * r[:, None])
    if G > 6:
        cov_cl = Bi @ (S.T @ S) @ Bi * (G / (G - 1.0)) * ((m - 1.0) / max(1.0, m - 6.0))
        cov = cov_max(cov_iid, _sym(cov_cl))
    else:
        cov = cov_iid
    if map_sigma_m > 0:
        Gs = _label_sums(g, G, J)
        cov = cov + map_sigma_m ** 2 * (Bi @ (Gs.T @ Gs) @ Bi)
    return _sym(cov), {"plane_sigma_m": float(np.sqrt(sigma2)), "clusters": G, "residuals": int(m),
                       "cluster_over_iid": float(np.trace(np.linalg.solve(cov_iid, cov)) / 6.0)}


def deskew_covariance(map_: StaticMap, xyz_k: np.ndarray, dt_s: np.ndarray, T: np.ndarray,
                      T_lidar_camera: np.ndarray, omega_sigma: float, velocity_sigma: float,
                      outside_s: np.ndarray | None = None, accel_sigma: float = 0.0,
                      max_points: int = 4000) -> np.ndarray:
    """Pose covariance (6x6) caused by what the deskew model gets wrong.

    The deskew moves each point by the camera rotation about the camera centre.  An error
    ``d_omega`` (rad/s, camera frame) of the angular velocity, and a LiDAR velocity ``v``
    (m/s, ``lidark`` frame) the rotation-only model does not have (the rig turns about a
    point away from the camera centre, or translates), displace a point of time offset
    ``dt`` by ``dt (R_X d_omega) x (p - t_X) + dt v``.  The least-squares pose absorbs part
    of that shear: ``d_x = -(J^T J)^-1 J^T A theta`` with ``A`` the point-to-plane
    sensitivity to ``theta = [d_omega, v]``; with ``theta ~ N(0, diag(omega_sigma^2 I,
    velocity_sigma^2 I))`` the covariance is ``G Sigma G^T``.  Computed on at most
    ``max_points`` of the deskewed points ``xyz_k`` (N,3) with their offsets ``dt_s`` (N,)
    seconds from ``t_k``; the result does not depend on how densely the scan is sampled.

    ``outside_s`` (N,): how far each point's time lies outside the rotation track's samples
    (where the angular velocity is held constant); an angular acceleration of
    ``accel_sigma`` rad/s^2 there rotates the point by ``accel (outside^2 / 2)``, a third,
    independent block of ``theta``.
    """
    n = xyz_k.shape[0]
    if n < 10 or (omega_sigma <= 0 and velocity_sigma <= 0 and accel_sigma <= 0):
        return np.zeros((6, 6))
    outside_s = np.zeros(n) if outside_s is None else np.asarray(outside_s, np.float64)
    if n > max_points:
        sel = np.linspace(0, n - 1, max_points).astype(np.int64)
        xyz_k, dt_s, outside_s = xyz_k[sel], dt_s[sel], outside_s[sel]
    cfg = map_.config
    map_xyz, map_n = _map_arrays(map_)
    idx, d = _nearest(map_, xyz_k @ T[:3, :3].T + T[:3, 3])
    inl = d < _final_gate(cfg)
    if inl.sum() < 10:
        return np.zeros((6, 6))
    p, tau, out = xyz_k[inl], dt_s[inl], outside_s[inl]
    _, J, _ = _plane_terms(p, T, map_xyz, map_n, idx[inl])
    nr = J[:, 3:]  # n^T R
    R_x, t_x = T_lidar_camera[:3, :3], T_lidar_camera[:3, 3]
    # n^T R (a x lever) = a . (lever x R^T n) with a = dt R_X d_omega: row dt (lever x nr) R_X
    rot_rows = _cross_rows(p - t_x, nr) @ R_x
    A = np.concatenate([tau[:, None] * rot_rows, tau[:, None] * nr, (0.5 * out * out)[:, None] * rot_rows], axis=1)
    B = J.T @ J
    Gm = np.linalg.solve(_sym(B) + 1e-12 * np.trace(B) * np.eye(6), J.T @ A)
    Sigma = np.diag([omega_sigma ** 2] * 3 + [velocity_sigma ** 2] * 3 + [accel_sigma ** 2] * 3)
    return _sym(Gm @ Sigma @ Gm.T)


def _final_gate(cfg: RegistrationConfig) -> float:
    gates = tuple(cfg.refine_correspondence_m)
    return float(gates[-1]) if gates else float(cfg.max_correspondence_m)


def _information(cov: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(_sym(cov))
    if not np.all(np.isfinite(w)) or w[-1] <= 0:
        return np.zeros((6, 6))
    w = np.maximum(w, 1e-12 * w[-1])
    return _sym((V / w) @ V.T)


def register_scan(map_: StaticMap, scan_xyz: np.ndarray, init_T_lidar0_lidark: np.ndarray, t_k: int = 0,
                  *, passes: str = "all", scan_voxel_m: float | None = None) -> LidarPose:
    """GICP of a deskewed scan (``lidark`` frame, (N,3)) against the static map.

    GICP runs with the wide gate ``max_correspondence_m`` (the basin), then again with each
    of the shrinking gates ``refine_correspondence_m``: points the map does not explain
    (surfaces outside the static stage's view, edges, mixed returns) otherwise pull the pose.
    ``passes``: "all" (the above); "refine" when the start is already a converged pose of
    this window (a re-deskew with a slightly changed extrinsic): the wide-gate pass is
    skipped, the same optimum when the start lies inside the last gate, half the GICP time;
    "wide" only the wide-gate pass (a rough pose, e.g. for a closed-form hand-eye start;
    its covariance then comes from the wide gate's inliers).  The narrow gates register with
    ``cfg.refine_registration_type``, the wide one with ``cfg.wide_registration_type``, when that is
    "VGICP" (small_gicp; else ``cfg.registration_type``).  ``scan_voxel_m`` overrides the
    config's scan downsampling (coarser: faster and rougher, for such a first pass).
    The covariance is :func:`scan_covariance` of the inliers of the last gate (the same
    computation for both backends), times ``covariance_inflation``; ``information`` is its
    inverse.  :func:`localise_window` adds the deskew term.
    """
    cfg = map_.config
    scan_xyz = np.asarray(scan_xyz, np.float64)
    init = np.asarray(init_T_lidar0_lidark, np.float64)
    if scan_xyz.shape[0] < 50:
        return LidarPose(t_k, init.copy(), np.zeros((6, 6)), False, f"only {scan_xyz.shape[0]} points in the window",
                         num_points=int(scan_xyz.shape[0]))
    gates = (cfg.max_correspondence_m,) + tuple(float(g) for g in cfg.refine_correspondence_m)
    n_wide = 1  # gates[:n_wide] are the wide one (GICP), the rest narrow (cfg.refine_registration_type)
    if passes == "refine" and len(gates) > 1:
        gates, n_wide = gates[1:], 0
    elif passes == "wide":
        gates = gates[:1]
    elif passes not in ("all", "refine"):
        raise RegistrationError(f"GICP passes {passes!r} is not one of all, refine, wide")
    voxel = float(cfg.scan_voxel_m if scan_voxel_m is None else scan_voxel_m)
    if not voxel > 0:
        raise RegistrationError(f"scan_voxel_m must be > 0, got {scan_voxel_m!r}")
    if map_.backend == "small_gicp":
        import small_gicp

        src, _ = small_gicp.preprocess_points(scan_xyz, downsampling_resolution=voxel,
                                              num_neighbors=cfg.num_neighbors, num_threads=cfg.num_threads)
        T = init
        converged = True
        for i_gate, gate in enumerate(gates):
            voxels = getattr(map_, "_voxels" if i_gate >= n_wide else "_wide_voxels", None)
            if voxels is not None:  # VGICP (cfg.refine_registration_type / wide_registration_type)
                res = small_gicp.align(voxels, src, init_T_target_source=T, max_correspondence_distance=gate,
                                       num_threads=cfg.num_threads, max_iterations=cfg.max_iterations,
                                       rotation_epsilon=cfg.rotation_epsilon_rad,
                                       translation_epsilon=cfg.translation_epsilon_m)
            else:
                res = small_gicp.align(map_._cloud, src, map_._tree, init_T_target_source=T,
                                       registration_type=cfg.registration_type, max_correspondence_distance=gate,
                                       num_threads=cfg.num_threads, max_iterations=cfg.max_iterations,
                                       rotation_epsilon=cfg.rotation_epsilon_rad,
                                       translation_epsilon=cfg.translation_epsilon_m)
            T = np.asarray(res.T_target_source, np.float64)
            converged = converged and bool(res.converged)
        src_pts = np.asarray(src.points())[:, :3]
    else:
        import open3d as o3d

        reg = o3d.pipelines.registration
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan_xyz)).voxel_down_sample(voxel)
        src.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(cfg.num_neighbors))
        T = init
        for gate in gates:
            res = reg.registration_generalized_icp(
                src, map_._cloud, gate, T, reg.TransformationEstimationForGeneralizedICP(),
                reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=cfg.max_iterations))
            T = np.asarray(res.transformation, np.float64)
        converged = True
        src_pts = np.asarray(src.points)
    # fitness, RMSE and covariance measured the same way for both backends
    map_xyz, map_n = _map_arrays(map_)
    in_map = src_pts @ T[:3, :3].T + T[:3, 3]
    idx, d = _nearest(map_, in_map)
    inl = d < cfg.max_correspondence_m
    fitness = float(inl.mean()) if d.size else 0.0
    rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    fin = d < gates[-1]
    diag: dict = {}
    if fin.sum() > 12:
        cov, diag = scan_covariance(src_pts[fin], T, map_xyz, map_n, idx[fin], cfg.information_cell_m,
                                    cfg.map_sigma_m)
        cov = cov * cfg.covariance_inflation
        info = _information(cov)
    else:
        cov, info = np.full((6, 6), np.nan), np.zeros((6, 6))
    # failure detection
    dT = np.linalg.inv(init) @ T
    jump_deg = float(np.degrees(np.linalg.norm(_so3_log(dT[:3, :3]))))
    jump_m = float(np.linalg.norm(dT[:3, 3]))
    # conditioning in comparable units: rotation scaled by the scan's RMS range (rad -> m)
    scale = np.concatenate([np.full(3, 1.0 / max(1e-3, float(np.sqrt(np.mean(np.sum(src_pts ** 2, 1)))))), np.ones(3)])
    info_m = info * scale[:, None] * scale[None, :]
    eig = np.linalg.eigvalsh(info_m) if np.all(np.isfinite(info_m)) else np.array([0.0, 1.0])
    ratio = float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0
    reasons = []
    if not converged:
        reasons.append("GICP did not converge")
    if fitness < cfg.min_fitness:
        reasons.append(f"low fitness {fitness:.2f} < {cfg.min_fitness}")
    if rmse > cfg.max_rmse_m:
        reasons.append(f"large residual rmse {rmse:.3f} m > {cfg.max_rmse_m}")
    if ratio < cfg.min_information_ratio:
        reasons.append(f"degenerate geometry (information eigenvalue ratio {ratio:.1e})")
    if jump_deg > cfg.max_jump_deg or jump_m > cfg.max_jump_m:
        reasons.append(f"moved {jump_deg:.1f} deg / {jump_m:.2f} m from the initial guess")
    diag.update({"inliers": int(inl.sum()), "inliers_final_gate": int(fin.sum()), "jump_deg": jump_deg,
                 "jump_m": jump_m, "information_ratio": ratio, "backend": map_.backend})
    return LidarPose(t_k, T, info, not reasons, "; ".join(reasons), fitness, rmse, int(scan_xyz.shape[0]),
                     diagnostics=diag, covariance=cov)


def localise_window(recording: Recording, map_: StaticMap, t_k: int, half_window_ns: int, omega,
                    T_lidar_camera: np.ndarray, init_T_lidar0_lidark: np.ndarray, *, deskew_points: bool = True,
                    passes: str = "all", scan_voxel_m: float | None = None) -> LidarPose:
    """Points of the window around ``t_k``, deskewed with ``omega`` (3,) rad/s or a
    :class:`RotationTrack` and the extrinsic, registered to the map.

    The pose covariance is the scan term of :func:`register_scan` plus the deskew term of
    :func:`deskew_covariance` (angular-velocity error ``omega_rel_sigma |omega| +
    omega_abs_sigma``; unmodelled LiDAR velocity ``deskew_lever_m |omega| +
    deskew_velocity_mps``), times ``covariance_inflation``.  ``passes``, ``scan_voxel_m``: see :func:`register_scan`."""
    pts, h = window_points(recording, t_k, half_window_ns, map_.config)
    return _localise_points(map_, pts, h, t_k, omega, T_lidar_camera, init_T_lidar0_lidark, deskew_points,
                            passes, scan_voxel_m)


def _localise_points(map_: StaticMap, pts: LidarPoints, h: int, t_k: int, omega, T_lidar_camera: np.ndarray,
                     init_T_lidar0_lidark: np.ndarray, deskew_points: bool = True, passes: str = "all",
                     scan_voxel_m: float | None = None) -> LidarPose:
    """:func:`localise_window` on the window's points ``pts`` (half width ``h`` ns) already read."""
    cfg = map_.config
    X = np.asarray(T_lidar_camera, np.float64)
    t_k = int(t_k)
    xyz = deskew(pts, t_k, omega, X) if deskew_points else pts.xyz.astype(np.float64)
    pose = register_scan(map_, xyz, init_T_lidar0_lidark, t_k, passes=passes, scan_voxel_m=scan_voxel_m)
    pose.half_window_ns = h
    if deskew_points and pose.covariance is not None and np.all(np.isfinite(pose.covariance)) and len(pts) >= 10:
        w = omega.omega_at(np.array([t_k]))[0] if isinstance(omega, RotationTrack) else np.asarray(omega, np.float64)
        wn = float(np.linalg.norm(w))
        s_w = cfg.omega_rel_sigma * wn + cfg.omega_abs_sigma
        s_v = cfg.deskew_lever_m * wn + cfg.deskew_velocity_mps
        dt = (pts.t - np.int64(t_k)).astype(np.float64) * 1e-9
        if isinstance(omega, RotationTrack) and omega.times_ns.size >= 2:
            out = omega.unsupported_s(pts.t)
        else:  # one constant omega for the whole window: the window itself is the extrapolation
            out = np.abs(dt)
        C_d = deskew_covariance(map_, xyz, dt, pose.T_lidar0_lidark, X, s_w, s_v, out,
                                cfg.omega_accel_sigma) * cfg.covariance_inflation
        pose.diagnostics["outside_track_ms"] = float(out.max() * 1e3) if out.size else 0.0
        pose.covariance = _sym(pose.covariance + C_d)
        pose.information = _information(pose.covariance)
        pose.diagnostics["deskew_over_scan"] = float(np.trace(C_d) / max(1e-30, np.trace(pose.covariance - C_d)))
    return pose


def _conjugate(X: np.ndarray, R_c: np.ndarray) -> np.ndarray:
    """LiDAR motion of a camera rotation about the camera centre: ``X [R_c 0; 0 1] X^-1``."""
    T = np.eye(4)
    T[:3, :3] = R_c
    return X @ T @ np.linalg.inv(X)


def localise_windows(recording: Recording, map_: StaticMap, times_ns, half_window_ns: int, track: RotationTrack,
                     T_lidar_camera: np.ndarray, *, t_static_end: int | None = None, deskew_points: bool = True,
                     initial: list | None = None, passes: str = "all", passes_initial: str | None = None,
                     scan_voxel_m: float | None = None, workers: int = 1, chains: int = 1) -> list[LidarPose]:
    """:func:`localise_window` for every window centre in ``times_ns`` (sorted), chained.

    The first window (and any after which no registration succeeded yet) starts from the
    camera rotation integrated along ``track`` since ``t_static_end`` (default: the track's
    first sample; the camera is still before it), carried into the LiDAR by the extrinsic;
    later windows start from the previous successful pose times the camera rotation
    between the two centres, so the integration drift of the track does not accumulate.
    ``chains`` > 1 cuts the windows into that many contiguous runs, each chained on its own
    (its first window started from the track): independent, so they can run in parallel.
    ``initial`` (one 4x4 or None per window) overrides the start of the windows it gives
    (e.g. the current estimates when only the extrinsic used for deskewing changed);
    ``passes`` (see :func:`register_scan`) for every window, ``passes_initial`` (default the
    same) for those started from ``initial``: "refine" skips their wide-gate GICP pass;
    ``scan_voxel_m`` as :func:`register_scan`.  ``workers`` > 1: work that does not depend
    on other windows (the windows started from ``initial``, the chains) is shared with a
    helper process (:mod:`.parallel`, small_gicp backend); the poses are the same whatever
    ``workers`` is (the track's integration grid is grown beforehand, the same way).
    """
    from . import parallel

    X = np.asarray(T_lidar_camera, np.float64)
    times = np.asarray(times_ns, np.int64).reshape(-1)
    if times.size and np.any(np.diff(times) < 0):
        raise RegistrationError("window centres must be sorted in time")
    if passes not in ("all", "refine", "wide") or (passes_initial is not None
                                                    and passes_initial not in ("all", "refine", "wide")):
        raise RegistrationError(f"GICP passes {passes!r} / {passes_initial!r} is not one of all, refine, wide")
    t_ref = int(track.times_ns[0]) if t_static_end is None else int(t_static_end)
    if times.size and track.times_ns.size > 1:
        # the integration grid covers every point time of the windows before any window is
        # localised (and whatever the number of workers, so the poses do not depend on it)
        reach = int(max(half_window_ns, map_.config.max_half_window_ns))
        track._ensure_grid(int(min(times.min(), t_ref)) - reach, int(times.max()) + reach)
    how_given = passes if passes_initial is None else passes_initial
    given = [i for i in range(times.size) if initial is not None and initial[i] is not None]
    use_helper = int(workers) > 1 and map_.backend == "small_gicp"
    ctx = _PassContext(map_, track, X, deskew_points, scan_voxel_m, t_ref, recording, half_window_ns)
    if use_helper and ctx.path is not None:  # each process reads the windows it works on (_WINDOW)
        windows = [(_WINDOW, None)] * times.size
    else:
        windows = [window_points(recording, int(t), half_window_ns, map_.config) for t in times]
    done: dict[int, LidarPose] = {}
    if given:
        tasks = [(int(times[i]), windows[i][0], windows[i][1], np.asarray(initial[i], np.float64), how_given)
                 for i in given]
        if use_helper and len(tasks) > 1:
            key = ctx.send()
            res = parallel.run_split(tasks, ctx.one, _RemoteOne(key), workers)
        else:
            res = [ctx.one(t) for t in tasks]
        done = dict(zip(given, res))
    n_ch = max(1, min(int(chains), times.size))
    bounds = np.linspace(0, times.size, n_ch + 1).round().astype(int)
    runs = []
    for c in range(n_ch):
        idx = list(range(bounds[c], bounds[c + 1]))
        runs.append([(int(times[i]), windows[i][0], windows[i][1], done.get(i), passes) for i in idx])
    out_runs: list = [None] * n_ch
    pending = [c for c in range(n_ch) if any(item[3] is None for item in runs[c])]
    for c in range(n_ch):
        if c not in pending:
            out_runs[c] = [item[3] for item in runs[c]]
    if len(pending) > 1 and use_helper:
        key = ctx.send()
        res = parallel.run_split([runs[c] for c in pending], ctx.chain, _RemoteChain(key), workers)
    else:
        res = [ctx.chain(runs[c]) for c in pending]
    for c, r in zip(pending, res):
        out_runs[c] = r
    return [pose for run in out_runs for pose in run]


def shift_for_deskew(recording: Recording, map_: StaticMap, poses: list, half_window_ns: int, track: RotationTrack,
                     X_old: np.ndarray, X_new: np.ndarray, max_points: int = 4000, workers: int = 1) -> list:
    """Each registered pose carried, to first order, from a deskew with the extrinsic ``X_old``
    to one with ``X_new`` (4x4 ``T_lidar_camera``), without registering again.

    The deskew depends on the extrinsic only through the rotation of the camera's angular
    velocity into the LiDAR and the lever arm (:func:`deskew`): a small change of it moves a
    window's deskewed points by ``delta p_i`` (well under a millimetre for 0.2 deg / 2 cm at
    ~1 rad/s).  At the pose's optimum the point-to-plane residuals ``r_i = n_i . (T p_i - q_i)``
    (correspondences ``q_i``, ``n_i`` the nearest map points within the last gate) then change by
    ``n_i . R delta p_i``, and the least-squares pose moves by ``d = -(J^T J)^-1 J^T (r_new -
    r_old)`` (right perturbation, [rot, trans]): ``T_new = T Exp(d)``.  Computed on at most
    ``max_points`` of the window's points (evenly spaced; the displacement field is smooth).
    The information is kept (the deskew term depends on the extrinsic only through the same
    small change).  Poses that are not ok are returned unchanged; ``poses[i]`` is the window
    around ``poses[i].t_k`` (``half_window_ns``, widened as :func:`window_points` does).
    ``workers`` > 1: the windows are shared with a helper process (:mod:`.parallel`, small_gicp
    backend), the same poses.

    Measured against a full re-deskew and GICP from the last pose (office 3 s + 4 s, 60
    windows): see benchmarks/RESULTS.md, "evlcal calibrate speed, issue 7, fifth pass"."""
    from . import parallel

    X_old = np.asarray(X_old, np.float64)
    X_new = np.asarray(X_new, np.float64)
    cfg = map_.config
    times = [int(p.t_k) for p in poses]
    if times and track.times_ns.size > 1:  # the same grid as localise_windows grows
        reach = int(max(half_window_ns, cfg.max_half_window_ns))
        track._ensure_grid(min(times) - reach, max(times) + reach)
    ctx = _PassContext(map_, track, X_new, True, None, 0, recording, half_window_ns, max_points)
    shared = int(workers) > 1 and map_.backend == "small_gicp" and len(poses) > 1
    lazy = shared and ctx.path is not None  # each process reads the windows it works on (_WINDOW)
    tasks = [(pose, (_WINDOW if lazy else ctx.shift_points(pose.t_k)) if pose.ok else None, X_old) for pose in poses]
    if shared:
        return parallel.run_split(tasks, ctx.shift, _RemoteShift(ctx.send()), workers)
    return [ctx.shift(t) for t in tasks]


def _shift_one(map_: StaticMap, pose: LidarPose, pts: LidarPoints | None, track: RotationTrack, X_old: np.ndarray,
               X_new: np.ndarray) -> LidarPose:
    """:func:`shift_for_deskew` of one pose on its window's (subsampled) points ``pts``."""
    import gtsam
    from dataclasses import replace as _replace

    if not pose.ok or pts is None or len(pts) < 50:
        return pose
    map_xyz, map_n = _map_arrays(map_)
    T = pose.T_lidar0_lidark
    p_old = deskew(pts, int(pose.t_k), track, X_old)
    p_new = deskew(pts, int(pose.t_k), track, X_new)
    idx, d = _nearest(map_, p_old @ T[:3, :3].T + T[:3, 3])
    inl = d < _final_gate(map_.config)
    if inl.sum() < 12:
        return pose
    r_old, J, _ = _plane_terms(p_old[inl], T, map_xyz, map_n, idx[inl])
    nr = J[:, 3:]  # rows n_i^T R
    dr = np.einsum("ij,ij->i", nr, p_new[inl] - p_old[inl])
    B = J.T @ J
    step = -np.linalg.solve(_sym(B) + 1e-12 * np.trace(B) * np.eye(6), J.T @ dr)
    T_new = T @ gtsam.Pose3.Expmap(step).matrix()
    diag = dict(pose.diagnostics)
    diag["deskew_shift"] = step.tolist()
    return _replace(pose, T_lidar0_lidark=T_new, diagnostics=diag)


_WINDOW = "window"
"""In a task instead of a window's points: the process running the task reads them (its own
:class:`LidarWindows` of the native file), so they do not go through the pipe."""


def _window_source(recording) -> str | None:
    """The native file a helper can read ``recording``'s windows from (a :class:`LidarWindows` or a
    native recording), else None."""
    from .io.native import native_path

    return recording.path if isinstance(recording, LidarWindows) else native_path(recording)


class _PassContext:
    """What every window of one :func:`localise_windows` (or :func:`shift_for_deskew`) call shares;
    the per-window and per-chain work, here or (by :meth:`send`, once per helper) in a helper
    process.  ``windows``: the recording (or :class:`LidarWindows`) whose windows of half width
    ``half_ns`` the tasks marked :data:`_WINDOW` read; ``shift_max_points``: the points a first-order
    shift uses."""

    def __init__(self, map_, track, X, deskew_points, scan_voxel_m, t_ref, windows=None, half_ns=0,
                 shift_max_points=4000):
        self.map_, self.track, self.X = map_, track, X
        self.deskew_points, self.scan_voxel_m, self.t_ref = deskew_points, scan_voxel_m, int(t_ref)
        self.windows, self.half_ns, self.shift_max_points = windows, int(half_ns), int(shift_max_points)
        self.path = None if windows is None else _window_source(windows)
        self._key = None

    def _window(self, t_k: int):
        if self.windows is None:  # a helper that could not open the file: the caller computes it
            from .parallel import HelperLost

            raise HelperLost("the helper process cannot read the recording's windows")
        return window_points(self.windows, int(t_k), self.half_ns, self.map_.config)

    def shift_points(self, t_k: int) -> LidarPoints:
        """The window's points a first-order shift uses: at most ``shift_max_points``, evenly spaced."""
        pts, _h = self._window(t_k)
        n = len(pts)
        return pts[np.linspace(0, n - 1, self.shift_max_points).astype(np.int64)] if n > self.shift_max_points else pts

    def one(self, task) -> LidarPose:
        t_k, pts, h, init, how = task
        if isinstance(pts, str):  # _WINDOW
            pts, h = self._window(t_k)
        return _localise_points(self.map_, pts, h, t_k, self.track, self.X, init, self.deskew_points, how,
                                self.scan_voxel_m)

    def chain(self, run) -> list[LidarPose]:
        """Windows (t_k, points, h, pose or None, passes) in time order: those without a pose
        are localised, each started from the last successful pose of the run (or the track)."""
        out, prev = [], None
        for t_k, pts, h, pose, how in run:
            if pose is None:
                if prev is None:
                    init = _conjugate(self.X, self.track.relative(self.t_ref, np.array([t_k]))[0])
                else:
                    init = prev.T_lidar0_lidark @ _conjugate(self.X, self.track.relative(prev.t_k, np.array([t_k]))[0])
                pose = self.one((t_k, pts, h, init, how))
            out.append(pose)
            if pose.ok:
                prev = pose
        return out

    def shift(self, task) -> LidarPose:
        """(pose, its window's points, the old extrinsic): :func:`shift_for_deskew` to ``self.X``."""
        pose, pts, X_old = task
        if isinstance(pts, str):  # _WINDOW
            pts = self.shift_points(pose.t_k)
        return _shift_one(self.map_, pose, pts, self.track, X_old, self.X)

    def send(self):
        """Put this context into the helper (the map only when the helper lacks it); its key."""
        import uuid

        from . import parallel

        if self._key is not None:
            return self._key
        self._key = uuid.uuid4().hex
        for ex in parallel.helpers(1):
            payload = _map_payload(self.map_, ex)
            f = parallel.submit(ex, _remote_context, self._key, self.map_._token, payload, self.track, self.X,
                                self.deskew_points, self.scan_voxel_m, self.t_ref, self.path, self.half_ns,
                                self.shift_max_points)
            if f is not None:
                ex._evlcal_map_token = self.map_._token
        return self._key


def _map_payload(map_: StaticMap, ex):
    """What the helper ``ex`` needs to rebuild ``map_``: None when it has it already."""
    import uuid

    if getattr(map_, "_token", None) is None:
        map_._token = uuid.uuid4().hex
    has_map = getattr(ex, "_evlcal_map_token", None) == map_._token
    return None if has_map else (map_._xyz, map_.config)


def share_map(map_: StaticMap, workers: int = 2) -> None:
    """Have the helper process (:mod:`.parallel`) build its copy of ``map_`` now, after the work it
    was given before, instead of at the first :func:`localise_windows` that shares windows with it
    (where this process would wait for it: the 5 cm map of a 3 s static stage takes ~0.3 s).
    Does nothing without a helper or with the open3d backend."""
    from . import parallel

    if int(workers) <= 1 or map_.backend != "small_gicp":
        return
    for ex in parallel.helpers(1):
        payload = _map_payload(map_, ex)
        if payload is not None and parallel.submit(ex, _remote_map, map_._token, payload) is not None:
            ex._evlcal_map_token = map_._token


def _remote_map(token, payload) -> None:
    st = parallel_state()
    if st.get("map", (None,))[0] != token:
        st.pop("ctx", None)
        st["map"] = (token, StaticMap(payload[0], payload[1]))


def _remote_context(key, token, payload, track, X, deskew_points, scan_voxel_m, t_ref, path=None, half_ns=0,
                    shift_max_points=4000) -> None:
    st = parallel_state()
    if payload is not None:
        st["map"] = (token, StaticMap(payload[0], payload[1]))
    if st.get("map", (None,))[0] != token:
        st.pop("ctx", None)
        return
    st["ctx"] = (key, _PassContext(st["map"][1], track, X, deskew_points, scan_voxel_m, t_ref,
                                   _helper_windows(path), half_ns, shift_max_points))


def _helper_windows(path: str | None) -> "LidarWindows | None":
    """The helper's :class:`LidarWindows` of the native file ``path`` (kept open,
    :func:`~.io.native.open_kept`), the same while the file is, so every pass of a calibration reads
    each window once here too; None without a path or when the file cannot be opened."""
    from .io.native import open_kept

    if path is None:
        return None
    st = parallel_state()
    rec = open_kept(path, st)
    if rec is None:
        return None
    got = st.get("windows")
    if got is None or got.recording is not rec:
        got = st["windows"] = LidarWindows(rec)
    return got


def parallel_state() -> dict:
    from .parallel import helper_state

    return helper_state()


def _helper_ctx(key) -> _PassContext:
    from .parallel import HelperLost

    k, ctx = parallel_state().get("ctx", (None, None))
    if k != key:
        raise HelperLost("the helper process lacks the localisation context")  # the caller computes it
    return ctx


class _RemoteOne:
    def __init__(self, key):
        self.key = key

    def __call__(self, task):
        return _helper_ctx(self.key).one(task)


class _RemoteShift:
    def __init__(self, key):
        self.key = key

    def __call__(self, task):
        return _helper_ctx(self.key).shift(task)


class _RemoteChain:
    def __init__(self, key):
        self.key = key

    def __call__(self, run):
        return _helper_ctx(self.key).chain(run)
