"""Contrast maximisation: the camera's angular velocity and a sharp event image per window.

Paper section III-C, Eqs. 1-4.  For the events of one window ``[t_k - dt/2, t_k + dt/2]``
we find the angular velocity ``omega`` (rad/s, camera frame) that makes the image of
warped events sharpest, measured by its variance.

Sign convention (tested against a known rotation)
-------------------------------------------------
``omega`` is the angular velocity of the camera expressed in the camera (body) frame:
``R_wc(t + dt) = R_wc(t) Exp(omega dt)``.  A static point's camera coordinates then obey
``X_c(t_k) = Exp(omega (t_i - t_k)) X_c(t_i)``, so an event at time ``t_i`` with undistorted
bearing ``b_i = [xn, yn, 1]`` is warped to ``t_k`` by ``b_i' = Exp(omega tau_i) b_i`` with
``tau_i = t_i - t_k`` (seconds).  (The public implementation of this paper returns
``-omega``; we do not.)

Pipeline of one objective evaluation
------------------------------------
raw event pixels -> undistorted normalized coordinates (the camera's per-pixel lookup
table) -> rotate the bearing exactly (Rodrigues, all events share the rotation axis, so the
per-event cost is a few multiply-adds) -> reproject to *ideal pinhole* pixels with the same
``K`` (:meth:`CameraModel.undistorted_pixels` coordinates) -> bilinear voting into a canvas
(``np.bincount``) -> Gaussian smoothing (``sigma_px``, zero border) -> ``f = Var(I)``.

The image counts events (every event votes 1); ``polarity=True`` in :class:`CmaxConfig`
makes it Eq. 1's polarity-weighted sum instead.  Counting is the default: both polarities
of an edge then reinforce each other, whereas the signed sum partly cancels where the two
edges of a thin structure coincide.

The canvas covers the undistorted image of the whole sensor plus a margin, in undistorted
pixel coordinates with an integer origin (:class:`Canvas`): canvas column ``j`` is
undistorted pixel ``u = u0 + j`` (pixel centres at integers), row ``i`` is ``v = v0 + i``.

Gradient (exact for this warp)
------------------------------
With ``R = (I_s - mean) 2/P`` blurred again (the zero-padded Gaussian is self-adjoint),
gathered through the four bilinear weights, we get ``df/du, df/dv`` per event; through the
projection ``df/dX'``; and with the SO(3) left Jacobian,
``d(Exp(tau w) b)/dw = -tau [X']x J_l(tau w)``, so
``df/dw = sum_i tau_i J_l(tau_i w)^T (X'_i x df/dX'_i)``; because ``tau_i w`` has a common axis
this is ``S0 - w x S1 + w x (w x S2)`` with three weighted sums over the events.  The
tests check it against finite differences of the same objective.

Optimisation
------------
BFGS (own code, backtracking line search) in pixel-scaled units (1 unit = the omega that
moves an event at the rms ``tau`` by one pixel).  A warm start (the previous window,
extrapolated) goes straight to all events: gradient, curvature (the Hessian of ``f`` by
forward differences of the analytic gradient, ``hessian_step_px``), then BFGS seeded with
that Hessian; when the curvature is not negative definite or the refinement moves more than
``direct_newton_px``, BFGS first runs on a time-uniform subsample at half resolution
(``coarse_events``, ``subsample_scale``) and the refinement is repeated from there.  The first
window, and any after a failure, start from a coarse grid on a 4x downscaled canvas
(``coarse_scales``) and BFGS down the pyramid.  ``converged`` requires a negative definite
curvature, BFGS convergence and a remaining Newton step below ``newton_tol_px``.  The
curvature (taken at the last linearisation point, within a fraction of a pixel of the
optimum) is returned as the measurement information; its scale is that of ``Var(I)``, not a
calibrated inverse covariance.

Acceleration (an extension of the paper's constant-velocity model)
-----------------------------------------------------------------
:func:`estimate_motion` can solve every window a second time with the angular acceleration
taken from its neighbours' first-pass omegas, pre-rotating each bearing by
``Exp(accel tau^2 / 2)`` (see :meth:`ContrastMaximizer.prepare`).  On the simulator this took
the median error from 1.3-1.8 % to 0.95-1.5 % and the 95th percentile from 4-6 % to 1.7-3.7 %;
the first pass then runs on the subsample only (``quick``), so both passes together cost less
than one full pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import CameraModel
from .errors import MotionError
from .recording import EventArray

__all__ = [
    "CmaxConfig",
    "Canvas",
    "WindowObjective",
    "EdgePixels",
    "WindowMotion",
    "ContrastMaximizer",
    "warp_normalized",
    "rotation_coefficients",
    "mean_polarity",
    "polarity_stride",
    "estimate_motion",
    "neighbour_acceleration",
]


# ---------------------------------------------------------------------------------------
# configuration and small value types
# ---------------------------------------------------------------------------------------

@dataclass
class CmaxConfig:
    """Parameters of contrast maximisation.

    sigma_px          Gaussian smoothing of the event image (pixels of the level).
    polarity          vote with the polarity (Eq. 1) instead of counting events.
    margin_px         canvas margin around the undistorted sensor (pixels).
    max_events        at most this many events per window are used (time-uniform stride).
    image_max_events  the sharp image (and its edge pixels) of a solved window from at most this
                      many events (0: the same as ``max_events``): omega can be fitted on fewer
                      events than the edge map is made of.
    coarse_events     size of the subsample on which BFGS runs before the full refinement.
    subsample_scale   pyramid level (canvas downscale) of that BFGS (the refinement is at 1).
    coarse_scales     pyramid levels (canvas downscale factors) for (re-)initialisation.
    omega_max         range of the initial grid search (rad/s) per axis.
    max_iters         BFGS iterations per level.
    xtol_px           convergence: step below this image displacement (pixels, at rms tau).
    sub_xtol_px       the same for the subsample BFGS (level pixels; Newton refines after it).
    newton_steps      quasi-Newton (BFGS) iterations on all events, seeded with the
                      finite-difference Hessian.
    newton_tol_px     converged only if the Newton step left at the end is below this (px).
    direct_newton_px  a warm start whose Newton refinement moves less than this (px) skips
                      the subsample stage.
    direct_newton     try that direct refinement at all (False: a warm start always runs the
                      subsample stage first - cheaper where warm starts are often a few pixels
                      off, when the attempt's four full evaluations are mostly wasted).
    hessian_step_px   finite-difference step for the curvature (pixels at rms tau).
    hessian_stride    the curvature from every n-th of the refinement's events, times n^2 (the
                      variance of a count image scales with the square of the events voting;
                      1: all events).  Measured on 10 windows of the office 3 s + 4 s (20-98 k
                      events): with 2 the trace came out 0.97-1.03 of the all-event one and its
                      shape (Frobenius-normalised) 0.5-3 % off; 4: 0.98-1.05 and 1.5-8 %.
                      Used when at least ``hessian_min_events`` events remain.
    hessian_min_events  see ``hessian_stride``.
    min_events        fewer usable events than this: solved, but not reported converged.
    max_reversal      second pass: a window whose angular velocity changes by more than this
                      fraction of its magnitude over half the window (|accel| T/2 > r |omega|:
                      the motion reverses inside it) is not reported converged.
    edge_sigmas       edge pixels: smoothed sharp image above mean + this many std.
    edge_min_neighbors  edge pixels: at least this many of the 8 neighbours are edges too.
    polarity_events   > 0: a solved window's edge pixels also get the mean polarity of the events
                      there (:attr:`EdgePixels.polarity`), voted in the sharp image's own warp from
                      every ``ceil(N / polarity_events)``-th event (capped like the image by
                      ``image_max_events``); 0: not computed.
    """

    sigma_px: float = 1.0
    polarity: bool = False
    margin_px: int = 8
    max_events: int = 400_000
    image_max_events: int = 0
    coarse_events: int = 8_000
    subsample_scale: int = 2
    coarse_scales: tuple[int, ...] = (4,)
    omega_max: float = 6.0
    max_iters: int = 40
    xtol_px: float = 0.01
    sub_xtol_px: float = 0.05
    newton_steps: int = 6
    newton_tol_px: float = 0.25
    direct_newton_px: float = 1.0
    direct_newton: bool = True
    hessian_step_px: float = 0.4
    hessian_stride: int = 1
    hessian_min_events: int = 10_000
    min_events: int = 5000
    max_reversal: float = 0.8
    edge_sigmas: float = 2.0
    edge_min_neighbors: int = 2
    polarity_events: int = 0

    def __post_init__(self):
        checks = {"sigma_px": self.sigma_px > 0, "margin_px": self.margin_px >= 0,
                  "max_events": self.max_events >= 100, "coarse_events": self.coarse_events >= 100,
                  "image_max_events": self.image_max_events == 0 or self.image_max_events >= 100,
                  "subsample_scale": self.subsample_scale >= 1, "omega_max": self.omega_max > 0, "max_iters": self.max_iters >= 1,
                  "xtol_px": self.xtol_px > 0, "sub_xtol_px": self.sub_xtol_px > 0, "newton_steps": self.newton_steps >= 0,
                  "hessian_step_px": self.hessian_step_px > 0, "edge_sigmas": self.edge_sigmas >= 0,
                  "hessian_stride": int(self.hessian_stride) >= 1, "hessian_min_events": self.hessian_min_events >= 0,
                  "min_events": self.min_events >= 0, "max_reversal": self.max_reversal > 0,
                  "edge_min_neighbors": 0 <= self.edge_min_neighbors <= 8,
                  "polarity_events": self.polarity_events == 0 or self.polarity_events >= 100}
        for name, ok in checks.items():
            if not ok:
                raise MotionError(f"CmaxConfig.{name} = {getattr(self, name)!r} is out of range")
        if not self.coarse_scales or any(int(s) < 1 for s in self.coarse_scales):
            raise MotionError(f"CmaxConfig.coarse_scales = {self.coarse_scales!r} must be integers >= 1")


@dataclass(frozen=True)
class Canvas:
    """The image grid of warped events, in undistorted pixel coordinates.

    Column ``j`` of the full-resolution canvas is undistorted pixel ``u = u0 + j``, row ``i``
    is ``v = v0 + i`` (pixel centres at integers); ``width x height`` pixels.
    """

    u0: int
    v0: int
    width: int
    height: int

    @classmethod
    def for_camera(cls, camera: CameraModel, margin_px: int = 8) -> "Canvas":
        """Bounding box of the undistorted sensor (clipped to twice the sensor) plus a margin."""
        lut = camera.normalized_lut()
        u = camera.fx * lut[:, 0] + camera.cx
        v = camera.fy * lut[:, 1] + camera.cy
        ok = np.isfinite(u) & np.isfinite(v)
        if not ok.any():
            raise MotionError("camera lookup table holds no finite undistorted pixel")
        w, h = camera.width, camera.height
        ulo = max(float(u[ok].min()), -0.5 * w)
        uhi = min(float(u[ok].max()), 1.5 * w)
        vlo = max(float(v[ok].min()), -0.5 * h)
        vhi = min(float(v[ok].max()), 1.5 * h)
        u0 = int(math.floor(ulo)) - margin_px
        v0 = int(math.floor(vlo)) - margin_px
        return cls(u0, v0, int(math.ceil(uhi)) + margin_px + 2 - u0, int(math.ceil(vhi)) + margin_px + 2 - v0)

    def pixel_coordinates(self, rows: np.ndarray, cols: np.ndarray, scale: int = 1) -> np.ndarray:
        """Undistorted pixel coordinates (N,2) [u, v] of canvas cells at a pyramid ``scale``."""
        return np.stack([self.u0 + scale * np.asarray(cols, np.float64),
                         self.v0 + scale * np.asarray(rows, np.float64)], axis=1)


def rotation_coefficients(s: np.ndarray, xp_dtype=np.float32, s_max: float | None = None):
    """``A = sin(t)/t``, ``B = (1-cos t)/t^2``, ``C = (t - sin t)/t^3`` of ``t = sqrt(s)``.

    A Taylor series in ``s`` (truncated where the next term is below the dtype's precision)
    for ``t <= 0.5``, the closed forms above that.  Returns three arrays like ``s``.
    """
    s = np.asarray(s)
    smax = float(np.max(s, initial=0.0)) if s_max is None else float(s_max)
    if smax > 0.25:
        t = np.sqrt(s.astype(np.float64))
        small = t < 1e-4
        ts = np.where(small, 1.0, t)
        a = np.where(small, 1.0 - s / 6.0, np.sin(ts) / ts)
        b = np.where(small, 0.5 - s / 24.0, (1.0 - np.cos(ts)) / ts ** 2)
        c = np.where(small, 1.0 / 6.0 - s / 120.0, (ts - np.sin(ts)) / ts ** 3)
        return a.astype(s.dtype), b.astype(s.dtype), c.astype(s.dtype)
    tol = 1e-9 if np.dtype(xp_dtype) == np.float32 else 1e-17
    # number of series terms after the constant: stop when smax^k/(2k+1)! < tol
    k, term = 0, 1.0
    while k < 6:
        k += 1
        term *= smax / ((2 * k) * (2 * k + 1))
        if term < tol:
            break
    a = _series(s, k, first=1.0, denom=lambda j: (2 * j) * (2 * j + 1))
    b = _series(s, k, first=0.5, denom=lambda j: (2 * j + 1) * (2 * j + 2))
    c = _series(s, k, first=1.0 / 6.0, denom=lambda j: (2 * j + 2) * (2 * j + 3))
    return a, b, c


def _series(s: np.ndarray, k: int, first: float, denom) -> np.ndarray:
    """``first * (1 - s/d1 (1 - s/d2 (...)))`` with ``k`` nested terms (Horner)."""
    out = np.full_like(s, 1.0)
    for j in range(k, 0, -1):
        out *= s
        out *= -1.0 / denom(j)
        out += 1.0
    out *= first
    return out


def warp_normalized(xn: np.ndarray, tau: np.ndarray, omega) -> np.ndarray:
    """Rotate undistorted normalized coordinates (N,2) by ``Exp(omega tau_i)`` and reproject.

    ``tau`` (N,) seconds, ``omega`` (3,) rad/s; returns (N,2) normalized coordinates at ``t_k``.
    Reference implementation (float64) of the warp the objective uses.
    """
    xn = np.asarray(xn, np.float64)
    tau = np.asarray(tau, np.float64)
    X, Y, Z = _rotate(xn[:, 0], xn[:, 1], tau, tau * tau, np.asarray(omega, np.float64))[:3]
    return np.stack([X / Z, Y / Z], axis=1)


def polarity_stride(n_usable: int, config: "CmaxConfig", max_events: int | None = None) -> int:
    """Every how many-th usable event the polarity of a window's edge pixels is voted from: at most
    ``max_events`` (None: ``config.polarity_events``) events, capped by ``config.image_max_events``."""
    cap = int(config.polarity_events) if max_events is None else int(max_events)
    if config.image_max_events:
        cap = min(cap, int(config.image_max_events)) if cap else int(config.image_max_events)
    return max(1, math.ceil(int(n_usable) / cap)) if cap else 1


def mean_polarity(count: np.ndarray, signed: np.ndarray, canvas: "Canvas", uv: np.ndarray) -> np.ndarray:
    """Mean event polarity (M,) in [-1, 1] at undistorted pixels ``uv`` (M,2): ``signed / count``
    of two smoothed canvas images (:meth:`WindowObjective.image_and_polarity`), each bilinear at
    ``uv``; 0 where no event voted."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if not uv.shape[0]:
        return np.empty(0)
    q = (uv - np.array([canvas.u0, canvas.v0], np.float64)).astype(np.float32)
    mx, my = q[:, 0:1].copy(), q[:, 1:2].copy()
    c = cv2.remap(np.ascontiguousarray(count, np.float32), mx, my, cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0).ravel()
    p = cv2.remap(np.ascontiguousarray(signed, np.float32), mx, my, cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0).ravel()
    return np.where(c > 1e-6, np.clip(p / np.maximum(c, 1e-6), -1.0, 1.0), 0.0).astype(np.float64)


def _cross(a, b) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross is slow for one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _rotate(x, y, tau, tau2, w):
    """``Exp(w tau) [x, y, 1]`` for all events: returns X, Y, Z and the coefficient arrays."""
    wx, wy, wz = (float(v) for v in w)
    n2 = wx * wx + wy * wy + wz * wz
    s = tau2 * n2
    A, B, C = rotation_coefficients(s, x.dtype, s_max=float(tau2.max(initial=0.0)) * n2)
    alpha = A * tau           # tau sin(t)/t
    beta = B * tau2           # tau^2 (1-cos t)/t^2
    d = x * wx
    d += y * wy
    d += wz                   # w . b
    # X' = b + alpha (w x b) + beta (w (w.b) - |w|^2 b)
    X = (wy - wz * y) * alpha
    X += (wx * d - n2 * x) * beta
    X += x
    Y = (wz * x - wx) * alpha
    Y += (wy * d - n2 * y) * beta
    Y += y
    Z = (wx * y - wy * x) * alpha
    Z += (wz * d - n2) * beta
    Z += 1.0
    return X, Y, Z, B, C


# ---------------------------------------------------------------------------------------
# the objective of one window at one pyramid level
# ---------------------------------------------------------------------------------------

class WindowObjective:
    """``f(omega) = Var(G_sigma * I(omega))`` for one set of events at one pyramid level.

    ``xn, yn`` undistorted normalized coordinates, ``tau`` seconds relative to ``t_k``,
    ``weight`` per-event vote (None = 1).  ``scale`` downsamples the canvas (level pixels
    are ``scale`` undistorted pixels).  ``dtype`` float32 (fast) or float64 (checks).

    Implementation: per window, a row matrix ``E = [tau, gamma, beta, alpha, x, y, 1,
    beta x, beta y, alpha x, alpha y]`` with ``alpha = tau A``, ``beta = tau^2 B``,
    ``gamma = tau^3 C`` (coefficients of :func:`rotation_coefficients`, series in tau^2
    whose powers of tau are precomputed, so one small matrix product gives them all).
    Then ``K Exp(w tau) b = Mw @ E[2:]`` is one more matrix product: ``K (b + alpha w x b +
    beta w x (w x b))``.  The gradient's per-event cross product ``X' x df/dX'`` is linear in
    ``(df/du, df/dv)`` with coefficients polynomial in the warped pixel offsets, so the sum
    over events is again a matrix product.  The votes go into a grid padded by two cells
    on every side; coordinates are clipped into it, so an event off the canvas votes into
    the padding, which the variance ignores (and whose gradient is zero: a clipped event's
    2x2 footprint lies wholly in the padding).  Events are processed in chunks of ``chunk`` so that each chunk's
    arrays stay in the CPU cache (padding events sit far off the canvas).
    """

    _MAX_TERMS = 5                      # series terms (in tau^2) for alpha, beta, gamma

    def __init__(self, camera: CameraModel, canvas: Canvas, xn, yn, tau, weight=None, *,
                 scale: int = 1, sigma_px: float = 1.0, dtype=np.float32, chunk: int = 32768):
        self.dtype = dt = np.dtype(dtype)
        n = int(np.shape(xn)[0])
        self.n = n
        self.scale = int(scale)
        self.canvas = canvas
        self.sigma = float(sigma_px)
        k = 2 * int(math.ceil(3.0 * self.sigma)) + 1      # kernel truncated at 3 sigma
        self._ksize = (k, k)
        self.W = int(math.ceil(canvas.width / scale))
        self.H = int(math.ceil(canvas.height / scale))
        self.P = self.W * self.H
        self._Wp, self._Hp = self.W + 4, self.H + 4          # padded grid, canvas at [2:H+2, 2:W+2]
        self.fx = camera.fx / scale
        self.fy = camera.fy / scale
        self.cx = (camera.cx - canvas.u0) / scale          # canvas coordinates
        self.cy = (camera.cy - canvas.v0) / scale
        self._cxp, self._cyp = self.cx + 2.0, self.cy + 2.0  # padded-grid coordinates
        self.evaluations = 0
        nc = max(1, -(-n // int(chunk)))
        L = max(1, -(-n // nc))                              # equal chunks
        self._nc, self._L = nc, L
        npad = nc * L
        t64 = np.zeros(npad)
        t64[:n] = np.asarray(tau, np.float64)
        self.tau = t64[:n]
        self.tau2 = (self.tau * self.tau).astype(dt)
        self._tau2max = float(self.tau2.max(initial=0.0))
        m = 2 * (self._MAX_TERMS - 1) + 3                    # powers tau^1 .. tau^(2K+3)
        powers = np.empty((nc, m, L), dt)                    # chunk-major: (nc, m, L)
        powers[:, 0, :] = t64.reshape(nc, L)
        for j in range(1, m):
            np.multiply(powers[:, j - 1, :], powers[:, 0, :], out=powers[:, j, :])
        self._powers = powers
        E = np.empty((nc, 11, L), dt)                        # (nc, 11, L)
        pad = np.full(npad, 1e4, dt)                         # padding: far off the canvas
        pad[:n] = xn
        E[:, 4, :] = pad.reshape(nc, L)
        pad[:n] = yn
        E[:, 5, :] = pad.reshape(nc, L)
        E[:, 6, :] = 1.0
        self.E = E
        if weight is None:
            self.weight = None
        else:
            wpad = np.zeros(npad, dt)
            wpad[:n] = weight
            self.weight = wpad.reshape(nc, L)
        self._uvz = np.empty((nc, 3, L), dt)
        self._axy = np.empty((nc, 2, L), dt)
        # per event the flat index of its top-left vote cell; the four corners are that index plus
        # self._offsets, voted (np.add.at) and gathered through views of the grid shifted by each offset:
        # no 4N index array to build.  The votes are summed in float64 in the order np.bincount summed
        # them (chunk, corner, event), so the image is bit-identical to the np.bincount one (float32 sums
        # were faster still, 1.2 -> 0.9 ms for 49 k events, but the online estimator's test recording
        # then ended 0.74 deg off instead of < 0.5: benchmarks/RESULTS.md, issue 7 sixth pass)
        self._base = np.empty((nc, L), np.intp)
        self._w4 = np.empty((nc, 4, L), np.float64)
        self._offsets = (0, 1, self._Wp, self._Wp + 1)
        self._img = np.empty(self._Hp * self._Wp, np.float64)
        self._grad_pad = np.zeros((self._Hp, self._Wp), dt)
        self._q6 = np.empty((6, L), dt)
        self._q6[0] = 1.0
        self._g2 = np.empty((2, L), dt)
        self._wg = np.empty((2, 3, L), dt)
        fx, fy = self.fx, self.fy
        self._Lu = np.array([[0, 0, 0, 0, -1 / fy, 0], [fx, 0, 0, 1 / fx, 0, 0], [0, 0, -fx / fy, 0, 0, 0]])
        self._Lv = np.array([[-fy, 0, 0, 0, 0, -1 / fy], [0, 0, 0, 0, 1 / fx, 0], [0, fy / fx, 0, 0, 0, 0]])

    # -- pieces --------------------------------------------------------------------------
    def _series_matrix(self, w: np.ndarray):
        """(4, 2K+3) coefficients turning powers of tau into [tau, gamma, beta, alpha], or
        None when the rotation in the window is too large for the series (closed form)."""
        n2 = float(w @ w)
        smax = self._tau2max * n2
        if smax > 0.25:
            return None
        tol = 1e-9 if self.dtype == np.float32 else 1e-17
        K, term = 0, 1.0
        while K < self._MAX_TERMS - 1:
            K += 1
            term *= smax / ((2 * K) * (2 * K + 1))
            if term < tol:
                break
        cf = np.zeros((4, 2 * K + 3))
        cf[0, 0] = 1.0                                                     # tau
        for j in range(K + 1):
            sj = (-n2) ** j
            cf[3, 2 * j] = sj / math.factorial(2 * j + 1)                  # alpha: tau^(2j+1)
            cf[2, 2 * j + 1] = sj / math.factorial(2 * j + 2)              # beta:  tau^(2j+2)
            cf[1, 2 * j + 2] = sj / math.factorial(2 * j + 3)              # gamma: tau^(2j+3)
        return cf.astype(self.dtype)

    def _closed_form(self, c: int, n2: float) -> None:
        Ec = self.E[c]
        t = self._powers[c, 0].astype(np.float64)
        s = t * t * n2
        A, B, C = rotation_coefficients(s, np.float64, s_max=float(s.max(initial=0.0)))
        Ec[0] = t
        Ec[1] = C * t * t * t
        Ec[2] = B * t * t
        Ec[3] = A * t

    def _warp_matrix(self, w: np.ndarray) -> np.ndarray:
        wx, wy, wz = w
        W1 = np.array([[0, -wz, wy], [wz, 0, -wx], [-wy, wx, 0]])    # [w]x
        W2 = W1 @ W1                                                  # [w]x^2
        K = np.array([[self.fx, 0, self._cxp], [0, self.fy, self._cyp], [0, 0, 1.0]])
        # columns for E[2:11] = [beta, alpha, x, y, 1, beta x, beta y, alpha x, alpha y]
        M = np.zeros((3, 9))
        M[:, 2:5] = np.eye(3)
        M[:, 0] = W2[:, 2]
        M[:, 5] = W2[:, 0]
        M[:, 6] = W2[:, 1]
        M[:, 1] = W1[:, 2]
        M[:, 7] = W1[:, 0]
        M[:, 8] = W1[:, 1]
        return (K @ M).astype(self.dtype)

    def _warp_vote(self, w: np.ndarray):
        """Warp every chunk and fill the voting indices / weights; returns the raw image."""
        cf = self._series_matrix(w)
        Mw = self._warp_matrix(w)
        n2 = float(w @ w)
        Wp, Hp = self._Wp, self._Hp
        L = self._L
        for c in range(self._nc):
            Ec = self.E[c]
            if cf is not None:
                np.matmul(cf, self._powers[c, : cf.shape[1]], out=Ec[0:4])
            else:
                self._closed_form(c, n2)
            np.multiply(Ec[2:4, None, :], Ec[4:6][None, :, :], out=Ec[7:11].reshape(2, 2, L))
            uvz = self._uvz[c]
            np.matmul(Mw, Ec[2:11], out=uvz)
            iz = np.reciprocal(uvz[2], out=uvz[2])
            uc = np.multiply(uvz[0], iz, out=uvz[0])
            vc = np.multiply(uvz[1], iz, out=uvz[1])
            np.maximum(uc, 0, out=uc)
            np.minimum(uc, Wp - 2, out=uc)
            np.maximum(vc, 0, out=vc)
            np.minimum(vc, Hp - 2, out=vc)
            ax, ay = self._axy[c]
            x0 = np.floor(uc)
            y0 = np.floor(vc)
            np.subtract(uc, x0, out=ax)
            np.subtract(vc, y0, out=ay)
            y0 *= Wp
            y0 += x0
            self._base[c] = y0
            w4 = self._w4[c]
            if self.weight is not None:
                p = self.weight[c]
                ax_w = ax * p
                np.multiply(ax_w, ay, out=w4[3])                # ax ay p
                np.subtract(ax_w, w4[3], out=w4[1])             # ax (1-ay) p
                np.multiply(ay, p, out=w4[2])
                w4[2] -= w4[3]                                   # (1-ax) ay p
                np.subtract(p, ax_w, out=w4[0])
                w4[0] -= w4[2]                                   # (1-ax)(1-ay) p
            else:
                np.multiply(ax, ay, out=w4[3])
                np.subtract(ax, w4[3], out=w4[1])
                np.subtract(ay, w4[3], out=w4[2])
                np.subtract(1.0, ax, out=w4[0])
                w4[0] -= w4[2]
        img = self._img
        img.fill(0.0)
        self._splat(img, zip(self._base, self._w4))
        return img.reshape(Hp, Wp)[2:-2, 2:-2].astype(self.dtype)

    def _splat(self, img: np.ndarray, chunks) -> None:
        """Add each chunk's bilinear votes into the flat padded image ``img`` (Hp * Wp, in place):
        ``chunks`` yields ``(base, w4)``, the events' top-left pixel index (L,) and their four corner
        weights (4, L), summed chunk by chunk, corner by corner, event by event (the order fixes the
        image to the last bit)."""
        for base, w4 in chunks:
            for j, o in enumerate(self._offsets):
                np.add.at(img[o:], base, w4[j])

    def _blur(self, img, dst=None):
        if dst is None:
            return cv2.GaussianBlur(img, self._ksize, self.sigma, borderType=cv2.BORDER_CONSTANT)
        return cv2.GaussianBlur(img, self._ksize, self.sigma, dst=dst, borderType=cv2.BORDER_CONSTANT)

    def _vote_every(self, every: int, polarity: np.ndarray | None) -> np.ndarray:
        """Raw image (H, W) of every ``every``-th event of the last warp, counted (``polarity``
        None) or weighted by ``polarity`` (n,) +-1.  The events are taken in chunks as an objective
        of just those events would take them, and summed in float64 in its order (chunk, corner,
        event), so the image is the one :meth:`image` of an objective of those events gives (to the
        last bit of its warp)."""
        n = self.n
        Wp, Hp = self._Wp, self._Hp
        base = self._base.ravel()[:n:every]
        w4 = self._w4.transpose(1, 0, 2).reshape(4, -1)[:, :n:every]
        if polarity is not None:
            w4 = w4 * np.asarray(polarity, np.float64)[::every][None, :]
        m = base.size
        nc = max(1, -(-m // 32768))
        L = max(1, -(-m // nc))
        img = np.zeros(Hp * Wp, np.float64)
        self._splat(img, ((base[c * L:(c + 1) * L], w4[:, c * L:(c + 1) * L]) for c in range(nc)))
        return img.reshape(Hp, Wp)[2:-2, 2:-2].astype(self.dtype)

    # -- public --------------------------------------------------------------------------
    def image(self, omega, smooth: bool = True) -> np.ndarray:
        """The (smoothed) image of warped events, (H, W) of this level."""
        img = self._warp_vote(np.asarray(omega, np.float64))
        return self._blur(img) if smooth else img

    def image_and_polarity(self, omega, polarity, every: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """From ONE warp of the events at ``omega`` (rad/s): ``(sharp, count, signed)``, the smoothed
        (H, W) image of all events (as :meth:`image`), and the smoothed images of every ``every``-th
        event counted and weighted by its polarity (``polarity`` (n,) +-1, this objective's events in
        order).  ``signed / count`` is the events' mean polarity per pixel (:func:`mean_polarity`)."""
        p = np.asarray(polarity).ravel()
        if p.shape[0] != self.n:
            raise MotionError(f"{p.shape[0]} polarities for the objective's {self.n} events")
        every = max(1, int(every))
        sharp = self._blur(self._warp_vote(np.asarray(omega, np.float64)))
        return sharp, self._blur(self._vote_every(every, None)), self._blur(self._vote_every(every, p))

    def warped_pixels(self, omega) -> np.ndarray:
        """Warped event positions (N,2) in undistorted pixels (full resolution coordinates),
        clipped to the canvas (events off it sit on its border)."""
        self._warp_vote(np.asarray(omega, np.float64))
        uv = self._uvz[:, :2, :].transpose(1, 0, 2).reshape(2, -1)[:, : self.n].astype(np.float64) - 2.0
        return np.stack([self.canvas.u0 + self.scale * uv[0], self.canvas.v0 + self.scale * uv[1]], axis=1)

    def value(self, omega) -> float:
        self.evaluations += 1
        mean, std = cv2.meanStdDev(self.image(omega))
        return float(std[0, 0]) ** 2

    def value_and_grad(self, omega) -> tuple[float, np.ndarray]:
        """``f`` and ``df/domega`` (3,) at ``omega`` (rad/s)."""
        self.evaluations += 1
        w = np.asarray(omega, np.float64)
        Is = self._blur(self._warp_vote(w))
        mean, std = cv2.meanStdDev(Is)
        f = float(std[0, 0]) ** 2
        Is -= float(mean[0, 0])
        Is *= 2.0 / self.P
        Gp = self._grad_pad
        Gp[2:-2, 2:-2] = self._blur(Is)
        G = Gp.ravel()
        Gs = [G[o:] for o in self._offsets]                    # the grid seen from each corner
        M = np.zeros((6, 6))
        g2, q6, wg = self._g2, self._q6, self._wg
        L = self._L
        for c in range(self._nc):
            base = self._base[c]
            g00, g10, g01, g11 = (np.take(g, base) for g in Gs)
            t1 = np.subtract(g10, g00, out=g10)                # g10 - g00
            t2 = np.subtract(g11, g01, out=g11)                # g11 - g01
            t3 = np.subtract(g01, g00, out=g01)                # g01 - g00
            d = np.subtract(t2, t1, out=g00)
            ax, ay = self._axy[c]
            np.multiply(ay, d, out=g2[0])
            g2[0] += t1                                        # df/du
            np.multiply(ax, d, out=g2[1])
            g2[1] += t3                                        # df/dv
            if self.weight is not None:
                g2 *= self.weight[c]
            uvz = self._uvz[c]                                 # [1, du, dv, du^2, du dv, dv^2]
            np.subtract(uvz[0], self._cxp, out=q6[1])
            np.subtract(uvz[1], self._cyp, out=q6[2])
            np.multiply(q6[1], q6[1], out=q6[3])
            np.multiply(q6[1], q6[2], out=q6[4])
            np.multiply(q6[2], q6[2], out=q6[5])
            np.multiply(self.E[c, 0:3][None, :, :], g2[:, None, :], out=wg)   # [tau, gamma, beta] x [gu, gv]
            M += wg.reshape(6, L) @ q6.T
        S = M[0:3] @ self._Lu.T + M[3:6] @ self._Lv.T      # rows: sums with tau, gamma, beta
        return f, S[0] - _cross(w, S[2]) + _cross(w, _cross(w, S[1]))


# ---------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------

@dataclass
class EdgePixels:
    """Edge event pixels of a sharp image: ``uv`` (M,2) undistorted pixel coordinates
    (float64, pixel centres) and ``strength`` (M,) smoothed image values there; ``polarity``
    (M,) the mean polarity of the events voted there, in [-1, 1], when computed (by
    :meth:`ContrastMaximizer.solve` with ``CmaxConfig.polarity_events``, or
    :func:`evlcal.service.event_polarity.edge_polarity`; None otherwise)."""

    uv: np.ndarray
    strength: np.ndarray
    polarity: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.uv.shape[0])


@dataclass
class WindowMotion:
    """Contrast maximisation result of one window.

    ``t_k`` centre (ns); ``t0, t1`` the window ``[t0, t1)`` (ns); ``omega`` (3,) rad/s camera
    frame (convention in the module doc); ``objective`` ``Var(I)`` at the optimum on all used
    events; ``curvature`` (3,3) its Hessian w.r.t. omega ((rad/s)^-2 units of the objective);
    ``n_events`` events used; ``converged`` honest flag: the optimiser converged to a
    maximum (``optimised``) and the window passed the reliability checks (enough events,
    no reversal of the motion inside it); ``evaluations`` objective evaluations
    (all levels); ``message`` what happened; ``accel`` (3,) rad/s^2 the angular acceleration
    the warp assumed (None: constant angular velocity).  ``sharp_image`` (canvas-sized float32, smoothed)
    and ``edges`` only when asked for; ``blurred_image`` the same at omega = 0.
    """

    t_k: int
    t0: int
    t1: int
    omega: np.ndarray
    objective: float
    curvature: np.ndarray
    n_events: int
    converged: bool
    evaluations: int = 0
    message: str = ""
    accel: np.ndarray | None = None
    optimised: bool = False
    sharp_image: np.ndarray | None = field(default=None, repr=False)
    blurred_image: np.ndarray | None = field(default=None, repr=False)
    edges: EdgePixels | None = field(default=None, repr=False)

    def to_dict(self) -> dict:
        return {"t_k": int(self.t_k), "t0": int(self.t0), "t1": int(self.t1),
                "omega": [float(v) for v in self.omega], "objective": float(self.objective),
                "curvature": [[float(v) for v in row] for row in np.asarray(self.curvature)],
                "n_events": int(self.n_events), "converged": bool(self.converged),
                "optimised": bool(self.optimised),
                "evaluations": int(self.evaluations), "message": self.message,
                "accel": None if self.accel is None else [float(v) for v in self.accel]}


# ---------------------------------------------------------------------------------------
# the solver
# ---------------------------------------------------------------------------------------

class ContrastMaximizer:
    """Angular velocity per event window by contrast maximisation, for one camera.

    ``solve(events, t_k, omega0=None)`` -> :class:`WindowMotion`.  ``omega0`` warm-starts
    (the previous window's result); without it the coarse grid + pyramid runs.
    ``pixel_mask`` (height, width) bool: events at True pixels (hot pixels) are ignored.
    """

    def __init__(self, camera: CameraModel, config: CmaxConfig | None = None, pixel_mask: np.ndarray | None = None):
        if camera is None:
            raise MotionError("contrast maximisation needs a camera model (recording has none; pass --camera)")
        self.camera = camera
        self._drop = None
        if pixel_mask is not None:
            m = np.asarray(pixel_mask, bool)
            if m.shape != (camera.height, camera.width):
                raise MotionError(f"pixel_mask has shape {m.shape}, expected {(camera.height, camera.width)} "
                                  f"(height, width of the camera)")
            if m.any():
                self._drop = m.ravel()
        self.config = config or CmaxConfig()
        self.canvas = Canvas.for_camera(camera, self.config.margin_px)
        lut = camera.normalized_lut()
        self._lutx = np.ascontiguousarray(lut[:, 0], np.float32)
        self._luty = np.ascontiguousarray(lut[:, 1], np.float32)
        self._f = 0.5 * (camera.fx + camera.fy)

    # -- preparing events -------------------------------------------------------------------
    def prepare(self, events: EventArray, t_k: int, *, stride: int = 1, dtype=np.float32, accel=None):
        """Undistorted normalized coordinates, tau (s) and votes of the usable events.

        ``accel`` (3,) rad/s^2, a known angular acceleration in the camera frame: the bearings
        are first rotated by ``Exp(accel tau^2 / 2)``, so that the warp with ``omega`` becomes
        ``Exp(omega tau) Exp(accel tau^2 / 2) ~ Exp(omega tau + accel tau^2 / 2)`` (the rotation
        of a linearly varying angular velocity, to first order in ``|omega| |accel| tau^3``).
        """
        events = self.usable(events)
        cam = self.camera
        if stride > 1:
            events = events[::stride]
        idx = events.y.astype(np.intp) * cam.width + events.x
        xn = self._lutx[idx]
        yn = self._luty[idx]
        tau64 = (events.t - np.int64(t_k)).astype(np.float64) * 1e-9
        if accel is not None and np.any(np.asarray(accel) != 0):
            t2 = tau64 * tau64
            X, Y, Z = _rotate(xn.astype(np.float64), yn.astype(np.float64), t2, t2 * t2,
                              0.5 * np.asarray(accel, np.float64))[:3]
            xn, yn = (X / Z).astype(np.float32), (Y / Z).astype(np.float32)
        weight = events.p.astype(dtype) if self.config.polarity else None
        return xn, yn, tau64.astype(dtype), weight

    def usable(self, events: EventArray) -> EventArray:
        """The events contrast maximisation uses: inside the sensor and not at a masked (hot) pixel."""
        cam = self.camera
        ok = events.in_sensor(cam.width, cam.height)
        if self._drop is not None:
            idx = np.where(ok, events.y.astype(np.intp) * cam.width + events.x, 0)
            ok &= ~self._drop[idx]
        return events if ok.all() else events[ok]

    def objective(self, events: EventArray, t_k: int, *, scale: int = 1, stride: int = 1,
                  dtype=np.float32, accel=None) -> WindowObjective:
        """The :class:`WindowObjective` of these events (all usable ones, or every ``stride``-th)."""
        xn, yn, tau, weight = self.prepare(events, t_k, stride=stride, dtype=dtype, accel=accel)
        return WindowObjective(self.camera, self.canvas, xn, yn, tau, weight, scale=scale,
                               sigma_px=self.config.sigma_px, dtype=dtype)

    # -- helpers ------------------------------------------------------------------------
    def _unit(self, obj: WindowObjective) -> float:
        """rad/s that moves an event at rms tau by one pixel of the level."""
        tau_rms = float(np.sqrt(np.mean(obj.tau2, dtype=np.float64))) if obj.n else 0.0
        return obj.scale / (self._f * max(tau_rms, 1e-6))

    def _bfgs(self, obj: WindowObjective, w0: np.ndarray, max_step_px: float = 3.0, xtol: float | None = None,
              hessian: np.ndarray | None = None, fg0=None, max_iters: int | None = None):
        """Maximise ``obj`` from ``w0``; returns (omega, f, converged, grad).

        ``hessian`` (3,3) of f w.r.t. omega, negative definite, seeds the inverse-Hessian
        estimate; ``fg0`` = (f, grad) at ``w0`` when already known.
        """
        cfg = self.config
        xtol = cfg.xtol_px if xtol is None else float(xtol)
        unit = self._unit(obj)
        z = np.asarray(w0, np.float64) / unit

        def fg(zz):
            f, g = obj.value_and_grad(zz * unit)
            return -f, -g * unit

        if fg0 is None:
            F, g = fg(z)
        else:
            F, g = -float(fg0[0]), -np.asarray(fg0[1], np.float64) * unit
        Hinv = None if hessian is None else np.linalg.inv(-np.asarray(hessian) * unit * unit)
        converged = False
        for _ in range(cfg.max_iters if max_iters is None else max_iters):
            gn = float(np.linalg.norm(g))
            if gn == 0.0:
                converged = True
                break
            d = -(Hinv @ g) if Hinv is not None else -g / gn
            if float(g @ d) >= 0:
                Hinv, d = None, -g / gn
            dn = float(np.linalg.norm(d))
            if Hinv is not None and dn < xtol:
                converged = True                  # the quasi-Newton step left is negligible
                break
            if dn > max_step_px:
                d *= max_step_px / dn
            step, accepted = 1.0, False
            while step > 1e-3:
                zn = z + step * d
                Fn, gn_vec = fg(zn)
                if Fn <= F + 1e-4 * step * float(g @ d):
                    accepted = True
                    break
                step *= 0.35
            if not accepted:
                converged = float(np.linalg.norm(step * d)) < 10 * xtol
                break
            s, y = zn - z, gn_vec - g
            sy = float(s @ y)
            if sy > 1e-12:
                if Hinv is None:
                    Hinv = np.eye(3) * (sy / float(y @ y))
                rho = 1.0 / sy
                V = np.eye(3) - rho * np.outer(s, y)
                Hinv = V @ Hinv @ V.T + rho * np.outer(s, s)
            z, F, g = zn, Fn, gn_vec
            if float(np.linalg.norm(s)) < xtol:
                converged = True
                break
        return z * unit, -F, converged, -g / unit

    def _initial_guess(self, events: EventArray, t_k: int, stride: int, accel=None) -> tuple[np.ndarray, int]:
        """Coarse grid on the coarsest level, then BFGS down the pyramid (without level 1)."""
        cfg = self.config
        scales = sorted({int(s) for s in cfg.coarse_scales}, reverse=True)
        evals = 0
        obj = self.objective(events, t_k, scale=scales[0], stride=stride, accel=accel)
        unit = self._unit(obj)
        spacing = 1.5 * unit                      # 1.5 coarse pixels at rms tau
        nxy = int(min(6, math.ceil(cfg.omega_max / spacing)))
        nz = int(min(3, math.ceil(cfg.omega_max / (3 * spacing))))
        axis_xy = np.arange(-nxy, nxy + 1) * spacing
        axis_z = np.arange(-nz, nz + 1) * 2 * spacing
        grid = np.stack(np.meshgrid(axis_xy, axis_xy, axis_z, indexing="ij"), -1).reshape(-1, 3)
        vals = np.array([obj.value(w) for w in grid])
        order = np.argsort(vals)[::-1][:3]
        best, best_f = None, -np.inf
        for w0 in grid[order]:
            w, f, _, _ = self._bfgs(obj, w0)
            if f > best_f:
                best, best_f = w, f
        evals += obj.evaluations
        for s in scales[1:]:
            o = self.objective(events, t_k, scale=s, stride=stride, accel=accel)
            best = self._bfgs(o, best)[0]
            evals += o.evaluations
        return best, evals

    def curvature(self, obj: WindowObjective, w: np.ndarray, g0: np.ndarray | None = None):
        """Hessian (3,3) of ``obj`` at ``w`` by forward differences of the analytic gradient."""
        h = self.config.hessian_step_px * self._unit(obj)
        if g0 is None:
            g0 = obj.value_and_grad(w)[1]
        H = np.empty((3, 3))
        for j in range(3):
            e = np.zeros(3)
            e[j] = h
            H[:, j] = (obj.value_and_grad(w + e)[1] - g0) / h
        return 0.5 * (H + H.T)

    def _refine(self, full: WindowObjective, w: np.ndarray, hess: WindowObjective | None = None):
        """Newton steps on all events with the finite-difference Hessian taken at the start.

        ``hess``: an objective on every n-th of ``full``'s events (``CmaxConfig.hessian_stride``)
        whose curvature, times ``(full.n / hess.n)^2``, stands for ``full``'s (None: ``full``'s own).
        Returns (omega, f, grad, H, ok, rest_px): ``ok`` False when H is not negative
        definite; ``rest_px`` the length of the Newton step still left at the end (pixels).
        """
        cfg = self.config
        unit = self._unit(full)
        f, g = full.value_and_grad(w)
        if hess is None or hess.n == 0:
            H = self.curvature(full, w, g)
        else:
            # the finite-difference step in pixels is set by the rms tau of the objective it is taken on
            H = self.curvature(hess, w) * (float(full.n) / float(hess.n)) ** 2
        if not np.all(np.linalg.eigvalsh(H) < 0):
            return w, f, g, H, False, np.inf
        w, f, _, g = self._bfgs(full, w, hessian=H, fg0=(f, g), max_iters=cfg.newton_steps)
        rest = float(np.linalg.norm(np.linalg.solve(H, g))) / unit
        return w, f, g, H, True, rest

    # -- one window ------------------------------------------------------------------------
    def solve(self, events: EventArray, t_k: int, omega0=None, *, t0: int | None = None,
              t1: int | None = None, with_images: bool = False, with_edges: bool = False,
              accel=None, quick: bool = False) -> WindowMotion:
        """Angular velocity of the window ``events`` (centre ``t_k`` ns).

        ``omega0`` (3,) rad/s warm start, or None for the coarse initialisation; ``accel``
        (3,) rad/s^2 a known angular acceleration (see :meth:`prepare`), or None (constant
        angular velocity, the paper's model).  ``quick``: stop after the subsample stage
        (no refinement on all events, curvature NaN) - a cheap first estimate.
        """
        cfg = self.config
        t0 = int(events.t[0]) if t0 is None and len(events) else (int(t_k) if t0 is None else int(t0))
        t1 = int(events.t[-1]) + 1 if t1 is None and len(events) else (int(t_k) if t1 is None else int(t1))
        events = self.usable(events)
        n_in = len(events)
        if n_in < 200:
            return WindowMotion(int(t_k), t0, t1, np.full(3, np.nan), float("nan"), np.full((3, 3), np.nan),
                                n_in, False, 0, f"too few events ({n_in}) in the window")
        full_stride = max(1, math.ceil(n_in / cfg.max_events))
        sub_stride = max(full_stride, math.ceil(n_in / cfg.coarse_events))
        evals = 0
        message = []
        full = None if quick else self.objective(events, t_k, stride=full_stride, accel=accel)
        hess = None
        hs = max(1, int(cfg.hessian_stride))
        if full is not None and hs > 1 and full.n >= hs * max(1, int(cfg.hessian_min_events)):
            hess = self.objective(events, t_k, stride=full_stride * hs, accel=accel)
        direct = None
        if omega0 is None or not np.all(np.isfinite(omega0)):
            w, e = self._initial_guess(events, t_k, sub_stride, accel)
            evals += e
            message.append("initialised by coarse grid + pyramid")
        else:
            w = np.asarray(omega0, np.float64)
            message.append("warm start")
            if not quick and cfg.direct_newton:
                # close warm starts: Newton on all events straight away (no subsample stage)
                direct = self._refine(full, w, hess)
                moved = float(np.linalg.norm(direct[0] - w)) / self._unit(full)
                if direct[4] and direct[5] < cfg.newton_tol_px and moved < cfg.direct_newton_px:
                    message.append("Newton on all events")
                else:
                    direct = None
        if quick:
            sub = self.objective(events, t_k, stride=sub_stride, scale=cfg.subsample_scale, accel=accel)
            w, f, conv_sub, _ = self._bfgs(sub, w, xtol=cfg.sub_xtol_px)
            evals += sub.evaluations
            message.append("quick: subsample only")
            ok = bool(conv_sub and np.all(np.isfinite(w)))
            if n_in < cfg.min_events:
                message.append(f"only {n_in} events (< min_events {cfg.min_events}): not reliable")
            return WindowMotion(int(t_k), t0, t1, w, f, np.full((3, 3), np.nan), sub.n, ok and n_in >= cfg.min_events,
                                evals, "; ".join(message), accel=None if accel is None else np.asarray(accel, np.float64),
                                optimised=ok)
        if direct is None:
            sub = self.objective(events, t_k, stride=sub_stride, scale=cfg.subsample_scale, accel=accel)
            w, _, conv_sub, _ = self._bfgs(sub, w, xtol=cfg.sub_xtol_px)
            evals += sub.evaluations
            if not conv_sub:
                message.append("BFGS on the subsample did not converge")
            w, f, g, H, newton_ok, rest_px = self._refine(full, w, hess)
        else:
            conv_sub = True
            w, f, g, H, newton_ok, rest_px = direct
        evals += full.evaluations
        eig = np.linalg.eigvalsh(H)
        neg_def = bool(np.all(eig < 0))
        enough = n_in >= cfg.min_events
        optimised = bool(conv_sub and newton_ok and neg_def and rest_px < cfg.newton_tol_px
                         and np.all(np.isfinite(w)))
        converged = optimised and enough
        if not enough:
            message.append(f"only {n_in} events (< min_events {cfg.min_events}): not reliable")
        if not neg_def:
            message.append(f"curvature not negative definite (eigenvalues {eig.tolist()})")
        elif rest_px >= cfg.newton_tol_px:
            message.append(f"Newton step still {rest_px:.2f} px")
        res = WindowMotion(int(t_k), t0, t1, w, f, H, full.n, converged, evals, "; ".join(message),
                           accel=None if accel is None else np.asarray(accel, np.float64), optimised=optimised)
        if with_images or with_edges:
            img_obj = full
            img_stride = max(1, math.ceil(n_in / cfg.image_max_events)) if cfg.image_max_events else full_stride
            if img_stride != full_stride:
                img_obj = self.objective(events, t_k, stride=img_stride, accel=accel)
            if with_edges and cfg.polarity_events:
                # the edge pixels' polarity from the same warp as the sharp image: every k-th of its
                # events voted counting and with its polarity (the events edge_polarity would take)
                every = max(1, round(polarity_stride(n_in, cfg) / img_stride))
                sharp, cnt, sgn = img_obj.image_and_polarity(w, events.p[::img_stride], every)
                res.edges = self.edge_pixels(sharp)
                res.edges.polarity = mean_polarity(cnt, sgn, self.canvas, res.edges.uv)
            else:
                sharp = img_obj.image(w)
                if with_edges:
                    res.edges = self.edge_pixels(sharp)
            if with_images:
                res.sharp_image = sharp
                res.blurred_image = img_obj.image(np.zeros(3))
        return res

    def images(self, events: EventArray, t_k: int, omega, accel=None) -> tuple[np.ndarray, np.ndarray]:
        """(blurred image at omega = 0, sharp image at ``omega``): smoothed, canvas-sized float32."""
        n_in = len(self.usable(events))
        stride = max(1, math.ceil(n_in / self.config.max_events))
        blurred = self.objective(events, t_k, stride=stride).image(np.zeros(3))
        return blurred, self.objective(events, t_k, stride=stride, accel=accel).image(np.asarray(omega, np.float64))

    # -- edges -----------------------------------------------------------------------------
    def edge_pixels(self, sharp: np.ndarray) -> EdgePixels:
        """Edge event pixels of a smoothed sharp image (canvas-sized): cells above
        ``mean + edge_sigmas * std`` of the non-empty cells, keeping only those with at least
        ``edge_min_neighbors`` such neighbours (isolated noise removed)."""
        cfg = self.config
        img = np.asarray(sharp, np.float32)
        nz = img[img > 1e-6]
        if nz.size == 0:
            return EdgePixels(np.empty((0, 2)), np.empty(0, np.float32))
        thr = float(nz.mean() + cfg.edge_sigmas * nz.std())
        mask = (img > thr).astype(np.uint8)
        if cfg.edge_min_neighbors > 0:
            k = np.ones((3, 3), np.float32)
            k[1, 1] = 0
            nb = cv2.filter2D(mask.astype(np.float32), -1, k, borderType=cv2.BORDER_CONSTANT)
            mask &= (nb >= cfg.edge_min_neighbors - 0.5).astype(np.uint8)
        rows, cols = np.nonzero(mask)
        return EdgePixels(self.canvas.pixel_coordinates(rows, cols), img[rows, cols])


# ---------------------------------------------------------------------------------------
# all windows of a recording
# ---------------------------------------------------------------------------------------

def estimate_motion(recording, windows, config: CmaxConfig | None = None, *, with_images: bool = False,
                    with_edges: bool = False, camera: CameraModel | None = None, progress=None,
                    acceleration: bool = True, max_accel_gap_ns: int = 250_000_000,
                    pixel_mask: np.ndarray | None = None) -> list[WindowMotion]:
    """Contrast maximisation over ``windows`` (objects with ``t_k, t0, t1`` ns, e.g. from
    :func:`evlcal.service.event_window.plan_windows`), in order.

    First pass (the paper's constant angular velocity): each window is warm-started from the
    last converged one (extrapolated linearly when the two last windows converged); the first window, and any window after a failure, starts from the
    coarse grid + pyramid.  A warm-started window that fails is retried once from the
    coarse initialisation and the better result kept.

    With ``acceleration=True`` (default) the first pass is quick (subsample stage only) and a
    second pass gives the result: hand-held motion reverses within tens of ms, so a constant
    omega over a 30-40 ms window is biased where it changes fastest.  The angular
    acceleration of each window is taken from the first-pass omegas of its converged
    neighbours (central difference, neighbours at most ``max_accel_gap_ns`` apart), and the
    window is solved in full with that acceleration in the warp
    (:meth:`ContrastMaximizer.prepare`), warm-started from its first-pass omega.  A window
    whose omega changes by more than ``max_reversal |omega|`` over half of it (the motion
    reverses inside it) is reported not converged.  ``pixel_mask`` (height, width) bool marks pixels to ignore (hot pixels, see
    :func:`evlcal.service.event_window.hot_pixels`).  ``progress(i, n)`` is called after
    each window solve when given.
    """
    camera = camera or recording.camera
    if camera is None:
        raise MotionError(f"recording {getattr(recording, 'source', '?')!r} has no camera model (pass --camera)")
    solver = ContrastMaximizer(camera, config, pixel_mask)
    out: list[WindowMotion] = []
    prev = None
    windows = list(windows)
    total = len(windows) * (2 if acceleration else 1)
    for i, win in enumerate(windows):
        ev = recording.events(win.t0, win.t1)
        kw = dict(t0=win.t0, t1=win.t1, with_images=with_images, with_edges=with_edges)
        guess = prev
        if prev is not None and len(out) >= 2 and out[-1].converged and out[-2].converged:
            # extrapolate linearly from the last two windows (hand-held motion is smooth)
            a, b = out[-2], out[-1]
            dt = (b.t_k - a.t_k) * 1e-9
            if 0 < dt * 1e9 <= max_accel_gap_ns:
                guess = b.omega + (b.omega - a.omega) * ((win.t_k - b.t_k) * 1e-9 / dt)
        res = solver.solve(ev, win.t_k, guess, quick=acceleration, **kw)
        if not res.optimised and prev is not None and res.n_events >= 200:
            retry = solver.solve(ev, win.t_k, None, quick=acceleration, **kw)
            retry.evaluations += res.evaluations
            if retry.converged or not np.isfinite(res.objective) or retry.objective > res.objective:
                retry.message = "warm start failed, re-initialised; " + retry.message
                res = retry
        out.append(res)
        if res.converged:
            prev = res.omega
        elif not res.optimised:
            prev = None                   # an optimiser failure: re-initialise the next window
        if progress is not None:
            progress(i + 1, total)
    if not acceleration:
        return out
    accels = neighbour_acceleration(out, max_accel_gap_ns)
    final = []
    for i, (win, first, acc) in enumerate(zip(windows, out, accels)):
        ev = recording.events(win.t0, win.t1)
        kw = dict(t0=win.t0, t1=win.t1, with_images=with_images, with_edges=with_edges, accel=acc)
        w0 = first.omega if first.optimised else None
        res = solver.solve(ev, win.t_k, w0, **kw)
        if not res.optimised and w0 is not None and res.n_events >= 200:
            retry = solver.solve(ev, win.t_k, None, **kw)
            retry.evaluations += res.evaluations
            if retry.optimised or retry.objective > res.objective:
                retry.message = "warm start failed, re-initialised; " + retry.message
                res = retry
        res.evaluations += first.evaluations
        if acc is not None:
            res.message = "second pass with neighbour acceleration; " + res.message
            change = float(np.linalg.norm(acc)) * (win.t1 - win.t0) * 0.5e-9
            if res.converged and change > solver.config.max_reversal * float(np.linalg.norm(res.omega)):
                res.converged = False
                res.message += (f"; omega changes by {change:.2f} rad/s over half the window, more than "
                                f"{solver.config.max_reversal:g} |omega| (motion reverses): not reliable")
        else:
            res.message = "second pass (no neighbour acceleration); " + res.message
        final.append(res)
        if progress is not None:
            progress(len(windows) + i + 1, total)
    return final


def neighbour_acceleration(results: list[WindowMotion], max_gap_ns: int = 250_000_000) -> list[np.ndarray | None]:
    """Angular acceleration (3,) rad/s^2 per window from the omegas of its converged
    neighbours (central difference; one-sided at a gap), or None when it has none within
    ``max_gap_ns``."""
    ok = [r.converged and np.all(np.isfinite(r.omega)) for r in results]
    out: list[np.ndarray | None] = []
    for i, r in enumerate(results):
        lo = i - 1 if i > 0 and ok[i - 1] else (i if ok[i] else None)
        hi = i + 1 if i + 1 < len(results) and ok[i + 1] else (i if ok[i] else None)
        if lo is None or hi is None or lo == hi:
            out.append(None)
            continue
        dt = (results[hi].t_k - results[lo].t_k) * 1e-9
        if dt <= 0 or dt * 1e9 > max_gap_ns:
            out.append(None)
            continue
        out.append((results[hi].omega - results[lo].omega) / dt)
    return out
