"""Event polarity at the edges of a sharp event image, and the events' dark-side offset.

Seen through the camera's log response, a blurred intensity step changes fastest on its
dark side (``d log I / dx = (dI/dx) / I``), so the events of a pass crowd there and the ridge
of the image of warped events sits a fraction of a pixel *towards the dark side* of the
intensity edge (simulator: 0.03-0.25 px per recording, growing with the edge's contrast).
Unlike the event lag (:mod:`.event_lag`) it does not flip with the direction of motion;
but the events' polarity tells which side is dark: where an edge moves with its bright side
leading the pixels it sweeps brighten (positive events), so the dark side lies *ahead*,
along the flow across the edge.  With ``p`` the mean polarity of the events at an edge
pixel and ``s = sign(n . flow)`` (:func:`evlcal.service.event_lag.flow_signs`), the dark
side lies along ``sign(p) s n``.

Model (centroid ``c`` of the matched event pixels, unit normal ``n``, projected edge point
``u``, undistorted pixels of the window's sharp image)::

    n . (u - c) = lag * s + dark * sign(p) s + (what the extrinsic explains) + noise

``dark`` < 0 when the event edges sit on the dark side.  The dark-side regressor
``sign(p) s`` varies from edge to edge, so unlike a shift of the whole image (which is a
rotation of the camera to within 1-2 %) it is largely separable from the extrinsic.

:func:`edge_polarity` computes ``p`` at a window's edge pixels from its events at the
window's angular velocity; :func:`dark_signs` forms ``sign(p) s``; :func:`update_lag_dark`
is one alternating step estimating both offsets from a round's residuals, like
:func:`evlcal.service.event_lag.update_lag` for the lag alone.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["edge_polarity", "dark_signs", "LagDarkEstimate", "update_lag_dark", "POLARITY_EVENTS"]


# the edge pixels' polarity is voted from at most this many events of a window (a sixth of a 3 rad/s
# window's; the motion stage votes it with the same cap: CmaxConfig.polarity_events)
POLARITY_EVENTS = 25_000


def edge_polarity(camera, config, events, t_k: int, omega, uv: np.ndarray, *, accel=None,
                  pixel_mask: np.ndarray | None = None, max_events: int | None = POLARITY_EVENTS) -> np.ndarray:
    """Mean polarity (M,) in [-1, 1] of the events at the edge pixels ``uv`` (M,2, undistorted
    pixels of the window's sharp image, e.g. :attr:`evlcal.service.cmax.EdgePixels.uv`).

    The events (``EventArray``, ``t`` ns, ``p`` +-1) are warped to ``t_k`` (ns) with ``omega``
    (3,) rad/s and ``accel`` (3,) rad/s^2 (camera frame, the window's contrast-maximisation
    result) and voted into the sharp image's canvas, counting and with their polarity, both
    smoothed like the sharp image (``config.sigma_px``); ``p`` is their ratio, bilinear at ``uv``
    (0 where no event voted).  ``config`` the :class:`~evlcal.service.cmax.CmaxConfig` of the
    motion stage; every ``ceil(N / max_events)``-th event (None: ``config.image_max_events``; 25 k
    keeps it at a sixth of the events of a 3 rad/s window).

    The motion stage computes the same inside contrast maximisation's own final warp of the window
    (``CmaxConfig.polarity_events``, :meth:`~evlcal.service.cmax.ContrastMaximizer.solve`); this is
    the stand-alone form, for windows solved without it."""
    from .cmax import ContrastMaximizer, mean_polarity, polarity_stride

    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if not uv.shape[0]:
        return np.empty(0)
    cm = ContrastMaximizer(camera, replace(config, polarity=False), pixel_mask)
    usable = cm.usable(events)
    stride = polarity_stride(len(usable), config, 0 if max_events is None else max_events)
    obj = cm.objective(usable, int(t_k), stride=stride, accel=accel)
    _, cnt, pol = obj.image_and_polarity(np.asarray(omega, np.float64), usable.p[::stride])
    return mean_polarity(cnt, pol, cm.canvas, uv)


def dark_signs(polarity: np.ndarray, flow_signs: np.ndarray) -> np.ndarray:
    """``sign(p) * s`` (M,): +1 where the dark side of the matched edge lies along +n, -1
    along -n, 0 where the polarity or the flow across the edge is unknown."""
    p = np.asarray(polarity, np.float64).ravel()
    s = np.asarray(flow_signs, np.float64).ravel()
    if p.shape != s.shape:
        raise ValueError(f"polarity {p.shape} and flow signs {s.shape} differ in shape")
    return np.sign(p) * np.sign(s)


@dataclass
class LagDarkEstimate:
    """``lag_px``, ``dark_px`` the updated offsets (px); ``step_lag_px``, ``step_dark_px`` the
    changes this update made; ``rows`` correspondences used; ``balance`` mean flow sign and
    ``dark_balance`` mean dark sign (-1..1); ``applied`` / ``dark_applied`` False when the lag /
    the dark offset could not be separated from the extrinsic (the previous value is kept)."""

    lag_px: float
    dark_px: float
    step_lag_px: float
    step_dark_px: float
    rows: int
    balance: float
    dark_balance: float
    applied: bool
    dark_applied: bool

    @property
    def step_px(self) -> float:
        """The larger (in magnitude) of the two changes: the outer loop's convergence test
        (as :attr:`LagEstimate.step_px`) waits for both offsets to settle."""
        return self.step_lag_px if abs(self.step_lag_px) >= abs(self.step_dark_px) else self.step_dark_px

    def to_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in self.__dict__.items()}


def update_lag_dark(lag_px: float, dark_px: float, residuals: np.ndarray, signs: np.ndarray,
                    dark: np.ndarray, *, scale_px: float = 1.0, max_balance: float = 0.6,
                    lag_bounds_px: tuple[float, float] = (-0.5, 1.5),
                    dark_bounds_px: tuple[float, float] = (-0.6, 0.6), min_rows: int = 200) -> LagDarkEstimate:
    """One alternating step of both offsets from the residuals of a round.

    ``residuals`` (M,) px, ``n . (u - c)`` with the centroids already moved by ``lag_px * s +
    dark_px * sign(p) s``; ``signs`` (M,) the flow signs ``s``; ``dark`` (M,) :func:`dark_signs`.
    The robust (Cauchy, ``scale_px``) fit ``r = a s + b sign(p) s + c`` gives the steps ``a``,
    ``b``; a step is skipped when fewer than ``min_rows`` rows carry its regressor or the
    regressor's weighted mean exceeds ``max_balance`` (it would trade against the extrinsic);
    results clipped to the bounds."""
    r = np.asarray(residuals, np.float64).ravel()
    s = np.asarray(signs, np.float64).ravel()
    d = np.asarray(dark, np.float64).ravel()
    if not (r.shape == s.shape == d.shape):
        raise ValueError(f"residuals {r.shape}, signs {s.shape} and dark signs {d.shape} differ in shape")
    use = (s != 0) & np.isfinite(r)
    r, s, d = r[use], s[use], d[use]
    n = int(r.size)
    if n == 0:
        return LagDarkEstimate(float(lag_px), float(dark_px), 0.0, 0.0, 0, 0.0, 0.0, False, False)
    A = np.stack([s, d, np.ones_like(s)], axis=1)
    coef = np.zeros(3)
    w = np.ones(n)
    for _ in range(5):  # IRLS: Cauchy weights of what the (lag step, dark step, offset) fit leaves
        w = 1.0 / (1.0 + ((r - A @ coef) / scale_px) ** 2)
        Aw = A * w[:, None]
        M = A.T @ Aw
        if np.linalg.cond(M) > 1e8:
            break
        coef = np.linalg.solve(M, Aw.T @ r)
    balance = float(np.sum(w * s) / np.sum(w))
    dark_balance = float(np.sum(w * d) / np.sum(w))
    lag_ok = n >= min_rows and abs(balance) <= max_balance
    dark_ok = lag_ok and int(np.count_nonzero(d)) >= min_rows and abs(dark_balance) <= max_balance
    new_lag = float(np.clip(lag_px + coef[0], *lag_bounds_px)) if lag_ok else float(lag_px)
    new_dark = float(np.clip(dark_px + coef[1], *dark_bounds_px)) if dark_ok else float(dark_px)
    return LagDarkEstimate(new_lag, new_dark, new_lag - float(lag_px), new_dark - float(dark_px), n, balance,
                           dark_balance, lag_ok, dark_ok)
