"""Camera model: pinhole intrinsics plus lens distortion, vectorised both ways.

Frames and units: the camera frame is OpenCV's (x right, y down, z forward),
metres.  *Normalized* coordinates are ``(X/Z, Y/Z)`` of the undistorted ray;
*raw pixels* are what the sensor reports (distorted); *undistorted pixels* are
``K @ normalized`` - the ideal pinhole image with the same intrinsics, which
the event images and the point-to-edge factor use consistently.

Distortion models (the same equations as OpenCV, which the tests compare to):

* ``plumb_bob`` / ``radtan``: coefficients ``(k1, k2, p1, p2[, k3])``;
* ``equidistant`` (OpenCV fisheye / Kalibr ``equidistant``): ``(k1, k2, k3, k4)``;
* ``none``: no distortion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import CameraModelError

__all__ = ["CameraModel", "DISTORTION_MODELS"]

DISTORTION_MODELS = ("none", "plumb_bob", "radtan", "equidistant")
_ALIASES = {"rational_polynomial": None, "pinhole": "none", "": "none", "fisheye": "equidistant",
            "equi": "equidistant", "kannala_brandt": "equidistant"}


@dataclass
class CameraModel:
    """Pinhole camera with distortion.

    ``width``/``height`` in pixels; ``fx, fy, cx, cy`` in pixels; ``distortion``
    one of :data:`DISTORTION_MODELS`; ``coeffs`` its coefficients (see module doc).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: str = "none"
    coeffs: tuple[float, ...] = ()
    _lut: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    _r2max: float | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        model = str(self.distortion).lower()
        model = _ALIASES.get(model, model) if model in _ALIASES else model
        if model is None or model not in DISTORTION_MODELS:
            raise CameraModelError(f"distortion model {self.distortion!r} is not supported "
                                   f"(use one of {', '.join(DISTORTION_MODELS)})")
        self.distortion = "plumb_bob" if model == "radtan" else model
        try:
            w, h = float(self.width), float(self.height)
        except (TypeError, ValueError):
            raise CameraModelError(f"sensor size {self.width!r}x{self.height!r} is not a number") from None
        if not (np.isfinite(w) and np.isfinite(h)) or w != int(w) or h != int(h):
            raise CameraModelError(f"sensor size {self.width!r}x{self.height!r} is not whole pixels")
        self.width, self.height = int(w), int(h)
        if self.width <= 0 or self.height <= 0 or self.width > 65535 or self.height > 65535:
            raise CameraModelError(f"sensor size {self.width}x{self.height} is not valid")
        for name in ("fx", "fy", "cx", "cy"):
            try:
                v = float(getattr(self, name))
            except (TypeError, ValueError):
                raise CameraModelError(f"intrinsic {name} = {getattr(self, name)!r} is not a number") from None
            if not np.isfinite(v):
                raise CameraModelError(f"intrinsic {name} = {v} is not finite")
            setattr(self, name, v)
        if self.fx <= 0 or self.fy <= 0:
            raise CameraModelError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        try:
            c = [float(v) for v in self.coeffs]
        except (TypeError, ValueError):
            raise CameraModelError(f"distortion coefficients {self.coeffs!r} are not all numbers") from None
        if not all(np.isfinite(c)):
            raise CameraModelError(f"distortion coefficients {c} are not all finite")
        if self.distortion == "none":
            if any(c):
                raise CameraModelError(f"distortion 'none' takes no coefficients, got {c}")
            c = []
        elif self.distortion == "plumb_bob":
            if len(c) not in (4, 5, 8) or (len(c) == 8 and any(c[5:])):
                raise CameraModelError(f"plumb_bob takes (k1, k2, p1, p2[, k3]), got {len(c)} values: {c}")
            c = (c + [0.0])[:5]
        elif self.distortion == "equidistant":
            if len(c) != 4:
                raise CameraModelError(f"equidistant takes (k1, k2, k3, k4), got {len(c)} values: {c}")
        self.coeffs = tuple(c)

    # ---- construction / serialisation ---------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        """Coefficients in OpenCV's order for this model (cv2 or cv2.fisheye)."""
        return np.array(self.coeffs, dtype=np.float64)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "distortion": self.distortion, "coeffs": list(self.coeffs)}

    @classmethod
    def from_dict(cls, d: dict) -> "CameraModel":
        try:
            return cls(width=d["width"], height=d["height"], fx=d["fx"], fy=d["fy"], cx=d["cx"], cy=d["cy"],
                       distortion=d.get("distortion", "none"), coeffs=tuple(d.get("coeffs", ())))
        except KeyError as exc:
            raise CameraModelError(f"camera description lacks field {exc.args[0]!r}") from None

    # ---- distortion in normalized coordinates ------------------------------------
    def distort(self, xn: np.ndarray) -> np.ndarray:
        """Undistorted normalized (N,2) -> distorted normalized (N,2)."""
        xn = np.asarray(xn, np.float64)
        x, y = xn[:, 0], xn[:, 1]
        if self.distortion == "none":
            return xn.copy()
        if self.distortion == "plumb_bob":
            k1, k2, p1, p2, k3 = self.coeffs
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            return np.stack([xd, yd], axis=1)
        k1, k2, k3, k4 = self.coeffs
        r = np.hypot(x, y)
        th = np.arctan(r)
        th2 = th * th
        thd = th * (1 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))))
        scale = np.where(r > 1e-12, thd / np.maximum(r, 1e-300), 1.0)
        return xn * scale[:, None]

    def undistort_normalized(self, xd: np.ndarray, iterations: int = 30) -> np.ndarray:
        """Distorted normalized (N,2) -> undistorted normalized (N,2), by Newton's method."""
        xd = np.asarray(xd, np.float64)
        if self.distortion == "none":
            return xd.copy()
        if self.distortion == "equidistant":
            k1, k2, k3, k4 = self.coeffs
            rd = np.hypot(xd[:, 0], xd[:, 1])
            th = rd.copy()
            for _ in range(iterations):
                th2 = th * th
                f = th * (1 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4)))) - rd
                df = 1 + th2 * (3 * k1 + th2 * (5 * k2 + th2 * (7 * k3 + th2 * 9 * k4)))
                step = f / df
                th -= step
                if np.max(np.abs(step), initial=0.0) < 1e-15:
                    break
            th = np.clip(th, 0.0, np.pi / 2 - 1e-9)
            scale = np.where(rd > 1e-12, np.tan(th) / np.maximum(rd, 1e-300), 1.0)
            return xd * scale[:, None]
        k1, k2, p1, p2, k3 = self.coeffs
        u = xd.copy()
        for _ in range(iterations):
            x, y = u[:, 0], u[:, 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            fx_ = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd[:, 0]
            fy_ = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xd[:, 1]
            a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            c = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            d = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            det = a * d - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            dx = (d * fx_ - b * fy_) / det
            dy = (-c * fx_ + a * fy_) / det
            u[:, 0] -= dx
            u[:, 1] -= dy
            if max(np.max(np.abs(dx), initial=0.0), np.max(np.abs(dy), initial=0.0)) < 1e-15:
                break
        return u

    # ---- pixels <-> rays ---------------------------------------------------------------
    def pixels_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Raw (distorted) pixels (N,2) -> undistorted normalized coordinates (N,2)."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        xd = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        return self.undistort_normalized(xd)

    def normalized_to_pixels(self, xn: np.ndarray) -> np.ndarray:
        """Undistorted normalized (N,2) -> raw (distorted) pixels (N,2)."""
        xd = self.distort(np.asarray(xn, np.float64).reshape(-1, 2))
        return np.stack([self.fx * xd[:, 0] + self.cx, self.fy * xd[:, 1] + self.cy], axis=1)

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (N,2) -> unit bearing vectors (N,3) in the camera frame."""
        xn = self.pixels_to_normalized(uv)
        b = np.concatenate([xn, np.ones((xn.shape[0], 1))], axis=1)
        return b / np.linalg.norm(b, axis=1, keepdims=True)

    def max_normalized_radius2(self) -> float:
        """Largest squared normalized radius ``x^2 + y^2`` up to which the distortion is monotonic.

        Beyond it a radial polynomial folds back: far off-axis points (a spinning LiDAR's)
        would land inside the image, even mirrored.  ``inf`` when the model never folds.
        Found from the radial terms, then shrunk by 5 % for the tangential ones (which move
        the fold by well under 1 % for real lenses).  Cached.
        """
        if self._r2max is None:
            r2max = np.inf
            if self.distortion == "plumb_bob":
                k1, k2, _, _, k3 = self.coeffs
                # d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)] = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3, s = r^2
                coef = [7 * k3, 5 * k2, 3 * k1, 1.0]
            elif self.distortion == "equidistant":
                k1, k2, k3, k4 = self.coeffs
                # d/dth [th (1 + k1 th^2 + ... + k4 th^8)] in u = th^2; th < pi/2 for z > 0
                coef = [9 * k4, 7 * k3, 5 * k2, 3 * k1, 1.0]
            else:
                coef = None
            if coef is not None:
                coef = np.trim_zeros(np.asarray(coef, float), "f")
                roots = np.roots(coef) if coef.size > 1 else np.empty(0)
                real = roots[(np.abs(roots.imag) < 1e-12) & (roots.real > 0)].real
                if real.size:
                    s0 = float(real.min())
                    if self.distortion == "plumb_bob":
                        r2max = 0.95 * s0
                    elif np.sqrt(s0) < np.pi / 2:
                        r2max = float(np.tan(np.sqrt(0.95 * s0)) ** 2)
            self._r2max = r2max
        return self._r2max

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N,3) -> (raw pixels (N,2), mask of valid projections).

        A projection is valid when the point is in front (z > 0) and inside the range where
        the lens model is monotonic (:meth:`max_normalized_radius2`); pixels of invalid
        points are computed all the same but meaningless.
        """
        p = np.asarray(points, np.float64).reshape(-1, 3)
        front = p[:, 2] > 1e-9
        z = np.where(front, p[:, 2], 1.0)
        xn = p[:, :2] / z[:, None]
        r2max = self.max_normalized_radius2()
        if np.isfinite(r2max):
            front &= np.einsum("ij,ij->i", xn, xn) < r2max
        return self.normalized_to_pixels(xn), front

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Mask of pixel coordinates inside the sensor (pixel centres at integers)."""
        uv = np.asarray(uv)
        return ((uv[:, 0] >= -0.5 + margin) & (uv[:, 0] <= self.width - 0.5 - margin)
                & (uv[:, 1] >= -0.5 + margin) & (uv[:, 1] <= self.height - 0.5 - margin))

    def undistorted_pixels(self, xn: np.ndarray) -> np.ndarray:
        """Undistorted normalized (N,2) -> ideal pinhole pixels ``K @ [x, y, 1]``."""
        xn = np.asarray(xn)
        return np.stack([self.fx * xn[:, 0] + self.cx, self.fy * xn[:, 1] + self.cy], axis=1)

    # ---- fast path for integer event pixels ------------------------------------------
    def normalized_lut(self) -> np.ndarray:
        """(height*width, 2) float64 table of undistorted normalized coordinates of every
        integer pixel, index ``y * width + x``.  Computed once, then cached."""
        if self._lut is None:
            ys, xs = np.mgrid[0:self.height, 0:self.width]
            uv = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
            self._lut = self.pixels_to_normalized(uv)
        return self._lut

    def event_normalized(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Undistorted normalized coordinates (N,2) of integer raw pixels ``x, y`` (lookup)."""
        idx = np.asarray(y, np.int64) * self.width + np.asarray(x, np.int64)
        return self.normalized_lut()[idx]

    def event_bearings(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Unit bearings (N,3) of integer raw pixels ``x, y`` (lookup)."""
        xn = self.event_normalized(x, y)
        b = np.concatenate([xn, np.ones((xn.shape[0], 1))], axis=1)
        return b / np.linalg.norm(b, axis=1, keepdims=True)
