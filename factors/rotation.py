"""Rotation factors: camera rotation between windows from angular velocity, and hand-eye.

Frames and units
----------------
* ``R_k = R_cam0_camk`` (Rot3): the camera at window time ``t_k`` relative to the camera
  during the static stage.
* ``omega_k`` (3,), rad/s: the camera's angular velocity in its own (body) frame from
  contrast maximisation, ``R_wc(t + dt) = R_wc(t) Exp(omega dt)``; equivalently a static
  point's camera coordinates obey ``X_c(t) = Exp(omega (t' - t)) X_c(t')``.
* ``X = T_lidar_camera`` (Pose3), ``L_k = T_lidar0_lidark`` (Pose3).

Between factor (:func:`omega_between_measurement`, :func:`rotation_between_factor`):
``R_{k+1} = R_k Exp(omega_mid dt)`` with ``omega_mid = (omega_k + omega_{k+1}) / 2`` (the
trapezoid rule for omega linear in time over [t_k, t_{k+1}]).  GTSAM's native
``BetweenFactorRot3`` with residual ``Log(meas^-1 R_k^-1 R_{k+1})``.  Covariance to first
order: ``Cov(theta) = dt^2 (Cov(omega_k) + Cov(omega_{k+1})) / 4`` with
``Cov(omega) = inv(I_omega)`` the inverse of the per-window 3x3 CMax information.

Hand-eye factor (:class:`HandEyeFactor`): the LiDAR rotation is the camera rotation
conjugated by the extrinsic, ``R_Lk = R_X R_k R_X^T`` (from ``T_lidar0_lidark =
X T_cam0_camk X^-1``).  Residual (3 rows, rad) ``e = Log(R_Lk^T R_X R_k R_X^T)``; with
``E = Exp(e)`` and right perturbations (Pose3 rotation parts included):

* ``de/d rot(L_k) = -Jr^-1(e) E^T``
* ``de/d R_k      =  Jr^-1(e) R_X``
* ``de/d rot(X)   =  Jr^-1(e) R_X (R_k^T - I)``
* translation columns of X and L_k are zero.

:func:`hand_eye_rotation` gives the closed-form extrinsic rotation from paired LiDAR and
camera rotations (axis alignment, ``Log(R_Lk) = R_X Log(R_k)``, solved as Wahba's problem
by SVD): the motion-only start for the rotation-first strategy.
"""

from __future__ import annotations

import gtsam
import numpy as np

from ._checks import as_array, as_information, as_pose3, as_rot3, right_jacobian_inverse
from .errors import FactorInputError

__all__ = [
    "HandEyeFactor",
    "hand_eye_residual",
    "hand_eye_rotation",
    "omega_between_measurement",
    "rotation_between_factor",
]


def omega_between_measurement(omega_k, omega_k1, dt_s: float, information_k, information_k1):
    """Relative camera rotation ``R_k^-1 R_{k+1}`` measured from two CMax angular velocities.

    ``omega_*`` (3,) rad/s in the camera body frame, ``dt_s = t_{k+1} - t_k`` in seconds (> 0),
    ``information_*`` 3x3 information of each omega in (rad/s)^-2.  Returns ``(Rot3, info)``
    where ``info`` is the 3x3 information of the relative rotation in rad^-2.
    """
    w0 = as_array("omega_k", omega_k, (3,))
    w1 = as_array("omega_k1", omega_k1, (3,))
    dt = float(dt_s)
    if not np.isfinite(dt) or dt <= 0:
        raise FactorInputError(f"dt_s: must be a positive number of seconds, got {dt_s}")
    return _omega_between(w0, w1, dt, np.linalg.inv(as_information("information_k", information_k, 3)),
                          np.linalg.inv(as_information("information_k1", information_k1, 3)))


def _omega_between(w0: np.ndarray, w1: np.ndarray, dt: float, cov_k: np.ndarray, cov_k1: np.ndarray):
    """:func:`omega_between_measurement` on checked inputs, from the omegas' 3x3 covariances."""
    cov = (cov_k + cov_k1) * (dt * dt / 4.0)
    info = np.linalg.inv(cov)
    return gtsam.Rot3.Expmap(0.5 * (w0 + w1) * dt), 0.5 * (info + info.T)


def rotation_between_factor(key_k: int, key_k1: int, measured, information) -> gtsam.BetweenFactorRot3:
    """``BetweenFactorRot3(R_k, R_{k+1})`` with a Gaussian of the 3x3 ``information`` (rad^-2)."""
    noise = gtsam.noiseModel.Gaussian.Information(as_information("information", information, 3))
    return gtsam.BetweenFactorRot3(int(key_k), int(key_k1), as_rot3("measured", measured), noise)


_I3 = np.eye(3)


def _hand_eye(RX: np.ndarray, RL: np.ndarray, RC: np.ndarray, with_jacobian: bool):
    E = RL.T @ RX @ RC @ RX.T
    e = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(E)), dtype=np.float64).reshape(3)
    if not with_jacobian:
        return e, None
    Ji = right_jacobian_inverse(e)
    HX = np.zeros((3, 6))
    HX[:, :3] = Ji @ RX @ (RC.T - _I3)
    HL = np.zeros((3, 6))
    HL[:, :3] = -Ji @ E.T
    HR = Ji @ RX
    return e, (HX, HL, HR)


def hand_eye_residual(X, L, R) -> np.ndarray:
    """``Log(R_L^T R_X R R_X^T)`` (3,) rad for X, L (Pose3 or 4x4) and R (Rot3 or 3x3)."""
    RX = as_pose3("X", X).rotation().matrix()
    RL = as_pose3("L", L).rotation().matrix()
    return _hand_eye(RX, RL, as_rot3("R", R).matrix(), False)[0]


class HandEyeFactor:
    """Hand-eye rotation factor on ``(X: Pose3, L_k: Pose3, R_k: Rot3)``, 3 rows.

    ``information`` is a 3x3 matrix (rad^-2) or a scalar sigma in radians via ``sigma_rad``.
    With ``key_l=None`` the LiDAR pose is the constant ``lidar_pose`` (Pose3 or 4x4) and the
    factor is on ``(X, R_k)`` only.  The GTSAM factor is :attr:`factor`.
    """

    def __init__(self, key_x: int, key_l: int | None, key_r: int, *, sigma_rad: float | None = None,
                 information=None, lidar_pose=None):
        if (sigma_rad is None) == (information is None):
            raise FactorInputError("HandEyeFactor: give exactly one of sigma_rad or information")
        if information is None:
            if not np.isfinite(sigma_rad) or sigma_rad <= 0:
                raise FactorInputError(f"sigma_rad: must be a positive number, got {sigma_rad}")
            noise = gtsam.noiseModel.Isotropic.Sigma(3, float(sigma_rad))
        else:
            noise = gtsam.noiseModel.Gaussian.Information(as_information("information", information, 3))
        self.key_x, self.key_r = int(key_x), int(key_r)
        self.key_l = None if key_l is None else int(key_l)
        if self.key_l is None:
            if lidar_pose is None:
                raise FactorInputError("lidar_pose: required when key_l is None (constant LiDAR pose)")
            self.lidar_rotation = as_pose3("lidar_pose", lidar_pose).rotation().matrix()
            keys = [self.key_x, self.key_r]
        else:
            self.lidar_rotation = None
            keys = [self.key_x, self.key_l, self.key_r]
        self.factor = gtsam.CustomFactor(noise, keys, self._evaluate)

    def _evaluate(self, this, values: gtsam.Values, H):
        RX = values.atPose3(self.key_x).rotation().matrix()
        RC = values.atRot3(self.key_r).matrix()
        if self.key_l is None:
            e, J = _hand_eye(RX, self.lidar_rotation, RC, H is not None)
            if H is not None:
                H[0], H[1] = J[0], J[2]
        else:
            RL = values.atPose3(self.key_l).rotation().matrix()
            e, J = _hand_eye(RX, RL, RC, H is not None)
            if H is not None:
                H[0], H[1], H[2] = J
        return e


def hand_eye_rotation(lidar_rotations, camera_rotations, weights=None) -> np.ndarray:
    """Closed-form ``R_X`` (3x3) from paired rotations ``R_Lk`` and ``R_k`` (each (K,3,3)).

    Uses ``Log(R_Lk) = R_X Log(R_k)``: Wahba's problem on the rotation axes (scaled by angle),
    solved by SVD.  Needs at least two pairs with non-parallel axes; raises otherwise.
    ``weights`` (K,) default 1.  Any pair of absolute or relative rotations works, as long as
    both lists describe the same motion.
    """
    RL = as_array("lidar_rotations", lidar_rotations, (-1, 3, 3))
    RC = as_array("camera_rotations", camera_rotations, (RL.shape[0], 3, 3))
    w = np.ones(RL.shape[0]) if weights is None else as_array("weights", weights, (RL.shape[0],))
    a = np.array([gtsam.Rot3.Logmap(as_rot3(f"lidar_rotations[{i}]", r)) for i, r in enumerate(RL)]).reshape(-1, 3)
    b = np.array([gtsam.Rot3.Logmap(as_rot3(f"camera_rotations[{i}]", r)) for i, r in enumerate(RC)]).reshape(-1, 3)
    B = (w[:, None] * a).T @ b  # sum w a b^T
    s = np.linalg.svd(B, compute_uv=False)
    if s.size < 2 or s[1] <= 1e-9 * max(s[0], 1e-300):
        raise FactorInputError(
            f"hand_eye_rotation: the rotations span fewer than two axes (singular values {s.tolist()}); "
            "the motion does not determine the extrinsic rotation")
    u, _, vt = np.linalg.svd(B)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
