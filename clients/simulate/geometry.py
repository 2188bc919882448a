"""Small rigid-body helpers for the simulator (numpy, vectorised over leading axes).

Rotation vectors are in radians; ``so3_exp(w)`` is the matrix exponential of
``[w]x``.  Poses are 4x4 homogeneous matrices, ``T_a_b`` maps points of frame b
into frame a.
"""

from __future__ import annotations

import numpy as np

__all__ = ["hat", "so3_exp", "so3_log", "left_jacobian", "make_pose", "invert_pose", "transform_points"]


def hat(w: np.ndarray) -> np.ndarray:
    """(...,3) -> (...,3,3) cross-product matrices."""
    w = np.asarray(w, np.float64)
    z = np.zeros(w.shape[:-1])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1),
                     np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (...,3) -> rotation matrices (...,3,3)."""
    w = np.asarray(w, np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = hat(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (...,3,3) -> rotation vectors (...,3) (angles < pi)."""
    R = np.asarray(R, np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(cos)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.sin(th)
    small = th < 1e-6
    scale = np.where(small, 0.5 + th ** 2 / 12.0, th / (2.0 * np.where(small, 1.0, s)))
    return v * scale[..., None]


def left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): ``d/dt Exp(w(t)) = [J_l(w) w']x Exp(w)``; (...,3) -> (...,3,3)."""
    w = np.asarray(w, np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = hat(w)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0 - th ** 2 / 120.0, (ths - np.sin(ths)) / ths ** 3)
    return np.eye(3) + a * K + b * (K @ K)


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(...,3,3), (...,3) -> (...,4,4)."""
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(R, -(R @ T[..., :3, 3:])[..., 0])


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply one pose (4,4) to points (N,3)."""
    T = np.asarray(T, np.float64)
    return np.asarray(p, np.float64) @ T[:3, :3].T + T[:3, 3]
