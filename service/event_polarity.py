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
window's angular velocity; :func:`dark_signs` forms ``sign(p) s``, the offset's regressor in the
calibration graph, where it is estimated with the lag and X (:mod:`.event_lag`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

__all__ = ["edge_polarity", "dark_signs", "POLARITY_EVENTS"]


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
