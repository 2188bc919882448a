"""Event lag: how far the edges of a sharp event image trail the intensity edges, estimated from the data.

An event fires once the log intensity at a pixel has changed by the contrast threshold
since the pixel's last event, so along a moving edge the events of one pass sit on the
side the edge has already swept: the ridge of the image of warped events lies a fraction
of a pixel *behind* the intensity edge, along the image motion across it.  The offset
flips sign with the direction of motion, which is what separates it from the extrinsic:
a hand-held rotation sweeps each edge both ways.  Measured on the simulator (ESIM-style
events, 1 px blur, contrast thresholds 0.25): 0.27 px + 0.33 px m / depth, about 0.4 px at
2-4 m; real DVS pixels add their own latency, so the value is estimated per recording.

Model (the centroid of the matched event pixels ``c``, unit normal ``n``, projected edge
point ``u``, all undistorted pixels of the window's sharp image; ``s = sign(n . flow)``
with the image flow of the edge point under the window's angular velocity, the
association's :attr:`~evlcal.service.association.Association.flow_sign`)::

    n . (u - c) = lag * s + dark * sign(p) s + (what the extrinsic explains) + noise

with the dark-side offset of :mod:`.event_polarity`.  Both are variables of the calibration
graph (``evlcal.factors.graph.EDGE_OFFSET_KEY``), estimated with X: :func:`offset_design`
gives each row's regressors, :func:`separable_offsets` which of the two the rows can
separate from the extrinsic.
"""

from __future__ import annotations

import numpy as np

from .event_polarity import dark_signs

__all__ = ["MAX_BALANCE", "MIN_ROWS", "offset_design", "separable_offsets"]

MIN_ROWS = 200
"""An offset is estimated only from at least this many rows carrying its regressor."""

MAX_BALANCE = 0.6
"""... and only when its regressor's mean is at most this in magnitude: edges swept one way only
(or dark sides all on one side along n) make the offset a shift of all edges, which trades against
a rotation of the camera."""


def offset_design(assoc, dark: bool) -> np.ndarray:
    """(N, 1) or with ``dark`` (N, 2) regressors of an association's N rows on the edge offsets:
    ``[s]`` or ``[s, sign(p) s]`` (``s`` = ``assoc.flow_sign``, zero where the association has none;
    ``p`` = ``assoc.polarity``, required with ``dark``)."""
    s = np.zeros(len(assoc)) if assoc.flow_sign is None else np.asarray(assoc.flow_sign, np.float64)
    if not dark:
        return s[:, None].copy()
    if assoc.polarity is None:
        raise ValueError("offset_design: dark=True needs the association's polarity (got None)")
    return np.stack([s, dark_signs(assoc.polarity, s)], axis=1)


def separable_offsets(assocs, dark: bool, *, min_rows: int = MIN_ROWS,
                      max_balance: float = MAX_BALANCE) -> tuple[tuple | None, dict]:
    """Which edge offsets a set of associations can separate from the extrinsic: ``("lag",)``,
    ``("lag", "dark")`` (only with ``dark`` and every association carrying its polarity) or None,
    and a record ``{"rows", "balance"[, "dark_rows", "dark_balance"]}`` (rows carrying the
    regressor, its mean).  The lag needs ``min_rows`` moving rows and ``|balance| <= max_balance``;
    the dark-side offset the same of its own regressor, and the lag."""
    assocs = [a for a in assocs if len(a)]
    if not assocs or any(a.flow_sign is None for a in assocs):
        return None, {"rows": 0, "balance": 0.0}
    s = np.concatenate([a.flow_sign for a in assocs])
    moving = s[s != 0]
    rec = {"rows": int(moving.size), "balance": float(moving.mean()) if moving.size else 0.0}
    if moving.size < min_rows or abs(rec["balance"]) > max_balance:
        return None, rec
    if not dark or any(a.polarity is None for a in assocs):
        return ("lag",), rec
    d = np.concatenate([dark_signs(a.polarity, a.flow_sign) for a in assocs])
    d = d[d != 0]
    rec.update(dark_rows=int(d.size), dark_balance=float(d.mean()) if d.size else 0.0)
    if d.size < min_rows or abs(rec["dark_balance"]) > max_balance:
        return ("lag",), rec
    return ("lag", "dark"), rec
