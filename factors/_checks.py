"""Input validation and small SO(3) / SE(3) helpers shared by the factor modules (numpy)."""

from __future__ import annotations

import gtsam
import numpy as np

from .errors import FactorInputError

__all__ = [
    "as_array",
    "as_information",
    "as_intrinsics",
    "as_pose3",
    "as_rot3",
    "skew",
    "right_jacobian_inverse",
]


def as_array(name: str, value, shape: tuple, dtype=np.float64) -> np.ndarray:
    """``value`` as a finite float array of ``shape`` (``-1`` = any length), else an error."""
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise FactorInputError(f"{name}: not numeric ({exc})") from None
    if arr.ndim != len(shape) or any(s != -1 and s != a for s, a in zip(shape, arr.shape)):
        want = "x".join("N" if s == -1 else str(s) for s in shape)
        raise FactorInputError(f"{name}: expected shape ({want}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise FactorInputError(f"{name}: non-finite value {arr[tuple(bad)]} at index {tuple(int(b) for b in bad)}")
    return arr


def as_information(name: str, value, dim: int) -> np.ndarray:
    """A symmetric positive-definite ``dim x dim`` information matrix, else an error."""
    info = as_array(name, value, (dim, dim))
    asym = np.max(np.abs(info - info.T))
    if asym > 1e-6 * max(1.0, np.max(np.abs(info))):
        raise FactorInputError(f"{name}: not symmetric (max |A - A^T| = {asym:.3g})")
    info = 0.5 * (info + info.T)
    eig = np.linalg.eigvalsh(info)
    if eig[0] <= 0.0:
        raise FactorInputError(f"{name}: not positive definite (smallest eigenvalue {eig[0]:.3g})")
    return info


def as_intrinsics(value) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` of the ideal pinhole image in pixels, fx, fy > 0, from a 4-vector
    or a 3x3 ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (no skew)."""
    if np.shape(value) == (3, 3):
        K = as_array("intrinsics", value, (3, 3))
        if abs(K[0, 1]) > 1e-12 or np.max(np.abs(K[2] - [0, 0, 1])) > 1e-12 or abs(K[1, 0]) > 1e-12:
            raise FactorInputError(f"intrinsics: K must be [[fx,0,cx],[0,fy,cy],[0,0,1]], got {K.tolist()}")
        value = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    arr = as_array("intrinsics", value, (4,))
    if arr[0] <= 0 or arr[1] <= 0:
        raise FactorInputError(f"intrinsics: focal lengths must be > 0, got fx={arr[0]}, fy={arr[1]}")
    return float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3])


def as_pose3(name: str, value) -> gtsam.Pose3:
    """A ``gtsam.Pose3`` from a Pose3 or a 4x4 homogeneous matrix (rotation re-orthonormalised)."""
    if isinstance(value, gtsam.Pose3):
        return value
    m = as_array(name, value, (4, 4))
    if np.max(np.abs(m[3] - [0, 0, 0, 1])) > 1e-9:
        raise FactorInputError(f"{name}: last row must be [0 0 0 1], got {m[3].tolist()}")
    return gtsam.Pose3(as_rot3(name, m[:3, :3]), m[:3, 3].copy())


def as_rot3(name: str, value) -> gtsam.Rot3:
    """A ``gtsam.Rot3`` from a Rot3 or a 3x3 rotation matrix (checked, then re-orthonormalised)."""
    if isinstance(value, gtsam.Rot3):
        return value
    r = as_array(name, value, (3, 3))
    err = np.max(np.abs(r.T @ r - np.eye(3)))
    if err > 1e-5 or np.linalg.det(r) <= 0:
        raise FactorInputError(f"{name}: not a rotation matrix (|R^T R - I| = {err:.3g}, det = {np.linalg.det(r):.3g})")
    u, _, vt = np.linalg.svd(r)
    return gtsam.Rot3(u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt)


def skew(v: np.ndarray) -> np.ndarray:
    """``[v]x`` for one 3-vector (3x3) or for rows of an (N,3) array (N,3,3)."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def right_jacobian_inverse(phi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian of SO(3): ``Log(R Exp(d)) = Log(R) + Jr^-1(Log R) d + O(d^2)``."""
    e = np.asarray(phi, dtype=np.float64).reshape(3)
    theta = float(np.sqrt(e @ e))
    # [e]x written out (skew() is general over rows; the hand-eye callback calls this ~15 times per
    # window per solve)
    w = np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])
    if theta < 1e-5:
        coef = 1.0 / 12.0
    else:
        coef = 1.0 / theta**2 - (1.0 + np.cos(theta)) / (2.0 * theta * np.sin(theta))
    return np.eye(3) + 0.5 * w + coef * (w @ w)
