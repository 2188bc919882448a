"""Reading an extrinsic ``T_lidar_camera`` given by a user (``--init``, ``--extrinsic``, ``--center``).

Accepted forms of ``spec``:

* the word ``nominal``: the paper's nominal (camera looking along LiDAR +x, zero
  translation; :func:`evlcal.service.calibrator.nominal_extrinsic`);
* a JSON file holding an object with ``T_lidar_camera``: a 4x4 matrix (nested lists, or
  16 numbers row-major).  A ``result.json`` of ``evlcal calibrate`` and a simulator
  ``*.truth.json`` qualify;
* a JSON file holding an object with ``quaternion_wxyz`` (4 numbers, rotation of
  ``T_lidar_camera``, Hamilton, scalar first) and ``translation_m`` (3 numbers, metres,
  the camera centre in the LiDAR frame);
* a JSON file holding a bare 4x4 matrix.

``T_lidar_camera`` maps camera-frame points into the LiDAR frame (``p_lidar = T @ p_cam``).
A rotation that is not orthonormal within 1e-3, a quaternion whose norm is off 1 by more
than 1e-2, a last row other than ``[0, 0, 0, 1]`` or a non-finite entry is refused with a
:class:`~evlcal.service.errors.CalibrationError` naming the file, the key and the value;
small rounding is projected back onto SO(3).

Also here: :func:`rpy_deg` and :func:`extrinsic_to_dict` for printing and writing.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from evlcal.service.errors import CalibrationError

__all__ = ["read_extrinsic", "parse_extrinsic", "quaternion_to_matrix", "matrix_to_quaternion", "rpy_deg",
           "extrinsic_to_dict", "rotation_exp", "rotation_log", "NOMINAL"]

NOMINAL = "nominal"
_ORTHO_TOL = 1e-3
_QUAT_TOL = 1e-2


def _short(v, limit: int = 120) -> str:
    s = json.dumps(v) if not isinstance(v, str) else repr(v)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _numbers(v, n: int, where: str) -> np.ndarray:
    """``v`` as a flat float64 array of exactly ``n`` finite numbers, else an error naming ``where``."""
    try:
        if isinstance(v, (str, bytes, dict)) or v is None:
            raise TypeError
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where} = {_short(v)} is not a list of numbers") from None
    if a.size != n:
        raise CalibrationError(f"{where} has {a.size} numbers (shape {list(a.shape)}), expected {n}: {_short(v)}")
    a = a.reshape(-1)
    if not np.all(np.isfinite(a)):
        raise CalibrationError(f"{where} holds a non-finite value: {_short(v)}")
    return a


def quaternion_to_matrix(q_wxyz) -> np.ndarray:
    """3x3 rotation of a unit quaternion ``[w, x, y, z]`` (Hamilton)."""
    w, x, y, z = (float(c) for c in np.asarray(q_wxyz, np.float64) / np.linalg.norm(q_wxyz))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` (w >= 0) of a 3x3 rotation (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    cands = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    i = int(np.argmax(cands))
    if i == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif i == 1:
        s = 2.0 * np.sqrt(1.0 + 2 * R[0, 0] - tr)
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif i == 2:
        s = 2.0 * np.sqrt(1.0 + 2 * R[1, 1] - tr)
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + 2 * R[2, 2] - tr)
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """3x3 rotation of a rotation vector ``w`` (rad), Rodrigues."""
    w = np.asarray(w, np.float64)
    th = float(np.linalg.norm(w))
    Kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], np.float64)
    if th < 1e-12:
        return np.eye(3) + Kx
    return np.eye(3) + np.sin(th) / th * Kx + (1 - np.cos(th)) / th**2 * Kx @ Kx


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a 3x3 rotation (inverse of :func:`rotation_exp`)."""
    R = np.asarray(R, np.float64)
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = float(np.arccos(c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return 0.5 * v
    if th > np.pi - 1e-6:  # near pi: axis from the symmetric part
        ax = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(ax))
        ax = (R[:, i] + np.eye(3)[:, i]) / np.sqrt(2.0 * (1.0 + R[i, i]))
        return th * ax
    return th / (2.0 * np.sin(th)) * v


def rpy_deg(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (degrees) of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (the ROS / URDF convention)."""
    R = np.asarray(R, np.float64)
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(R[2, 0]) < 1.0 - 1e-9:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put everything into yaw
        roll = 0.0
        yaw = np.arctan2(-R[0, 1], R[1, 1])
    return np.degrees([roll, pitch, yaw])


def _check_matrix(T: np.ndarray, where: str) -> np.ndarray:
    T = T.reshape(4, 4)
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise CalibrationError(f"{where}: last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > _ORTHO_TOL:
        raise CalibrationError(f"{where}: the rotation block is not orthonormal (max |R^T R - I| = {err:.3g}): "
                               f"{R.tolist()}")
    det = float(np.linalg.det(R))
    if det < 0:
        raise CalibrationError(f"{where}: the rotation block is a reflection (det = {det:.3f})")
    U, _, Vt = np.linalg.svd(R)
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def parse_extrinsic(doc, source: str = "extrinsic") -> np.ndarray:
    """4x4 ``T_lidar_camera`` from a parsed JSON document (see the module doc); ``source``
    names it in errors."""
    if isinstance(doc, dict):
        if "T_lidar_camera" in doc:
            return _check_matrix(_numbers(doc["T_lidar_camera"], 16, f"{source}: key 'T_lidar_camera'"),
                                 f"{source}: key 'T_lidar_camera'")
        has_q, has_t = "quaternion_wxyz" in doc, "translation_m" in doc
        if has_q or has_t:
            if not (has_q and has_t):
                missing = "translation_m" if has_q else "quaternion_wxyz"
                raise CalibrationError(f"{source}: key {missing!r} is missing (quaternion_wxyz and translation_m "
                                       "go together)")
            q = _numbers(doc["quaternion_wxyz"], 4, f"{source}: key 'quaternion_wxyz'")
            nq = float(np.linalg.norm(q))
            if abs(nq - 1.0) > _QUAT_TOL:
                raise CalibrationError(f"{source}: key 'quaternion_wxyz' = {q.tolist()} is not a unit quaternion "
                                       f"(norm {nq:.4g})")
            t = _numbers(doc["translation_m"], 3, f"{source}: key 'translation_m'")
            T = np.eye(4)
            T[:3, :3] = quaternion_to_matrix(q)
            T[:3, 3] = t
            return T
        keys = sorted(doc)[:12]
        raise CalibrationError(f"{source}: no extrinsic in it: expected key 'T_lidar_camera' (4x4) or "
                               f"'quaternion_wxyz' + 'translation_m'; found keys {keys}")
    if isinstance(doc, list):
        return _check_matrix(_numbers(doc, 16, f"{source}: top-level matrix"), f"{source}: top-level matrix")
    raise CalibrationError(f"{source}: expected a JSON object or a 4x4 matrix, got {type(doc).__name__} "
                           f"{_short(doc)}")


def read_extrinsic(spec: str | Path) -> np.ndarray:
    """4x4 ``T_lidar_camera`` from ``spec``: the word ``nominal`` or a JSON file (module doc)."""
    if str(spec).strip().lower() == NOMINAL:
        from evlcal.service.calibrator import nominal_extrinsic

        return nominal_extrinsic()
    path = Path(spec)
    if not path.exists():
        raise CalibrationError(f"extrinsic file {str(spec)!r}: no such file (give a JSON file or the word "
                               f"'{NOMINAL}')")
    if path.is_dir():
        raise CalibrationError(f"extrinsic file {path}: is a directory, expected a JSON file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"extrinsic file {path}: cannot be read ({exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"extrinsic file {path}: not valid JSON ({exc.msg} at line {exc.lineno} "
                               f"column {exc.colno})") from None
    return parse_extrinsic(doc, f"extrinsic file {path}")


def extrinsic_to_dict(T: np.ndarray) -> dict:
    """``{"T_lidar_camera", "quaternion_wxyz", "translation_m", "rpy_deg"}`` of a 4x4 extrinsic."""
    T = np.asarray(T, np.float64).reshape(4, 4)
    return {"T_lidar_camera": T.tolist(), "quaternion_wxyz": matrix_to_quaternion(T[:3, :3]).tolist(),
            "translation_m": T[:3, 3].tolist(), "rpy_deg": rpy_deg(T[:3, :3]).tolist()}
