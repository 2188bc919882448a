"""PNG previews of contrast maximisation: the image of events at omega = 0 (blurred) next to
the warped, sharp image at the estimated omega, per window, in undistorted pixels."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import MotionError

__all__ = ["preview_image", "write_previews"]


def _to_u8(img: np.ndarray, top: float) -> np.ndarray:
    v = np.clip(np.asarray(img, np.float32) / max(top, 1e-12), 0.0, 1.0)
    return (255.0 * (1.0 - v)).astype(np.uint8)          # dark events on white


def preview_image(result) -> np.ndarray:
    """BGR uint8 image: blurred (left) | sharp (right) of one :class:`WindowMotion`
    computed with ``with_images=True``; both panels on the sharp image's 99.7th percentile."""
    if result.sharp_image is None or result.blurred_image is None:
        raise MotionError(f"window t_k={result.t_k} ns has no images (solve with with_images=True)")
    sharp, blurred = result.sharp_image, result.blurred_image
    nz = sharp[sharp > 0]
    top = float(np.percentile(nz, 99.7)) if nz.size else 1.0
    panels = [cv2.cvtColor(_to_u8(p, top), cv2.COLOR_GRAY2BGR) for p in (blurred, sharp)]
    gap = np.full((sharp.shape[0], 6, 3), 128, np.uint8)
    out = np.concatenate([panels[0], gap, panels[1]], axis=1)
    w = result.omega
    labels = ("omega = 0", f"omega = [{w[0]:+.3f} {w[1]:+.3f} {w[2]:+.3f}] rad/s" + ("" if result.converged else " (NOT converged)"))
    for x, text in zip((4, sharp.shape[1] + 10), labels):
        cv2.putText(out, text, (x, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 200), 1, cv2.LINE_AA)
    return out


def write_previews(recording, results, directory: str | Path, config=None, *, camera=None,
                   max_images: int = 40, pixel_mask=None) -> list[Path]:
    """Write ``window_<k>_<t_k>.png`` for up to ``max_images`` windows spread over ``results``
    (images recomputed from the recording's events, so results need not hold them)."""
    from .cmax import ContrastMaximizer

    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MotionError(f"preview directory {d}: {exc.strerror}") from None
    usable = [r for r in results if np.all(np.isfinite(r.omega))]
    if not usable:
        return []
    solver = ContrastMaximizer(camera or recording.camera, config, pixel_mask)
    pick = np.unique(np.linspace(0, len(usable) - 1, min(max_images, len(usable))).round().astype(int))
    paths = []
    for k in pick:
        r = usable[k]
        if r.sharp_image is None or r.blurred_image is None:
            r.blurred_image, r.sharp_image = solver.images(recording.events(r.t0, r.t1), r.t_k, r.omega, r.accel)
        p = d / f"window_{k:04d}_{r.t_k}.png"
        if not cv2.imwrite(str(p), preview_image(r)):
            raise MotionError(f"could not write preview {p}")
        paths.append(p)
        r.blurred_image = r.sharp_image = None
    return paths
