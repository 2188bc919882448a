"""Camera intrinsics from YAML files: ROS ``camera_calibration``, Kalibr camchain, DSEC ``cam_to_cam``.

:func:`load_camera_yaml` detects the layout and returns a
:class:`~evlcal.service.camera.CameraModel` (pixels for the intrinsics,
raw-sensor resolution, OpenCV distortion equations):

* **ROS** ``camera_calibration`` / ``camera_info_manager`` files: ``image_width``,
  ``image_height``, ``camera_matrix.data`` (3x3 row-major), ``distortion_model``
  (``plumb_bob`` / ``equidistant`` / ...) and ``distortion_coefficients.data``.
* **Kalibr** camchains: ``cam0: {camera_model: pinhole, intrinsics: [fu, fv, pu, pv],
  distortion_model: radtan | equidistant, distortion_coeffs: [...], resolution: [w, h]}``.
  The camera is ``cam0`` or the only one; ``FILE.yaml#cam1`` selects another.
* **DSEC** ``cam_to_cam.yaml``: ``intrinsics: {cam0: {camera_matrix: [fx, fy, cx, cy],
  distortion_coeffs, distortion_model, resolution}, ...}``; ``cam0`` (the left event
  camera) unless ``#camN`` names another.

OpenCV ``FileStorage`` headers (``%YAML:1.0``) and ``!!opencv-matrix`` nodes are
accepted.  Every error is a :class:`CameraModelError` naming the file and the key.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

from ..camera import CameraModel
from ..errors import CameraModelError

__all__ = ["load_camera_yaml", "parse_camera_yaml", "split_camera_spec"]

_CV_HEADER = re.compile(r"^%YAML[: ]1\.0\s*$", re.MULTILINE)


def split_camera_spec(spec: str | Path) -> tuple[Path, str | None]:
    """``"calib.yaml#cam1"`` -> ``(Path("calib.yaml"), "cam1")``; no ``#`` -> camera ``None``."""
    s = str(spec)
    if "#" in s:
        path, _, cam = s.rpartition("#")
        if path and cam and "/" not in cam:
            return Path(path), cam
    return Path(s), None


def _yaml_loader():
    from ruamel.yaml import YAML
    from ruamel.yaml.constructor import SafeConstructor

    class _CvConstructor(SafeConstructor):
        """Safe constructor that also reads OpenCV ``!!opencv-matrix`` nodes as ``{rows, cols, data}``."""

    def _opencv_matrix(constructor, node):
        m = constructor.construct_mapping(node, deep=True)
        return {"rows": m.get("rows"), "cols": m.get("cols"), "data": m.get("data")}

    _CvConstructor.add_constructor("tag:yaml.org,2002:opencv-matrix", _opencv_matrix)
    yaml = YAML(typ="safe", pure=True)
    yaml.Constructor = _CvConstructor
    return yaml


def _yaml_load(text: str, where: str):
    from ruamel.yaml.error import YAMLError

    text = _CV_HEADER.sub("", text, count=1)
    try:
        return _yaml_loader().load(io.StringIO(text))
    except YAMLError as exc:
        first = str(exc).strip().splitlines()
        raise CameraModelError(f"{where}: not valid YAML ({' '.join(s.strip() for s in first[:3])})") from None


def _get(d: dict, key: str, where: str, aliases: tuple[str, ...] = ()):
    for k in (key, *aliases):
        if isinstance(d, dict) and k in d:
            return d[k]
    raise CameraModelError(f"{where}: missing key {key!r}")


def _numbers(value, key: str, where: str, count: int | tuple[int, ...] | None = None) -> list[float]:
    if isinstance(value, dict) and "data" in value:  # {rows, cols, data}
        value = value["data"]
    if not isinstance(value, (list, tuple)):
        raise CameraModelError(f"{where}: key {key!r} must be a list of numbers, got {value!r}")
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        raise CameraModelError(f"{where}: key {key!r} holds a non-number: {list(value)!r}") from None
    counts = (count,) if isinstance(count, int) else count
    if counts is not None and len(out) not in counts:
        want = " or ".join(str(c) for c in counts)
        raise CameraModelError(f"{where}: key {key!r} must have {want} values, got {len(out)}: {out}")
    return out


def _model(where: str, **kw) -> CameraModel:
    try:
        return CameraModel(**kw)
    except CameraModelError as exc:
        raise CameraModelError(f"{where}: {exc}") from None


def _from_ros(d: dict, where: str) -> CameraModel:
    w = _get(d, "image_width", where)
    h = _get(d, "image_height", where)
    K = _numbers(_get(d, "camera_matrix", where), "camera_matrix.data", where, 9)
    if K[1] != 0.0 or K[3] != 0.0 or K[6] != 0.0 or K[7] != 0.0 or K[8] != 1.0:
        raise CameraModelError(f"{where}: camera_matrix.data {K} is not [fx, 0, cx, 0, fy, cy, 0, 0, 1] "
                               f"(skew is not supported)")
    coeffs_node = None
    for k in ("distortion_coefficients", "distortion_coefficents", "D"):
        if k in d:
            coeffs_node = d[k]
            break
    coeffs = _numbers(coeffs_node, "distortion_coefficients.data", where) if coeffs_node is not None else []
    model = d.get("distortion_model")
    if model is None:
        model = "plumb_bob" if coeffs else "none"
    return _model(where, width=w, height=h, fx=K[0], fy=K[4], cx=K[2], cy=K[5],
                  distortion=str(model), coeffs=tuple(coeffs))


def _from_kalibr_cam(c: dict, where: str) -> CameraModel:
    if not isinstance(c, dict):
        raise CameraModelError(f"{where}: camera entry must be a mapping, got {c!r}")
    cm = str(c.get("camera_model", "pinhole")).lower()
    if cm != "pinhole":
        raise CameraModelError(f"{where}: camera_model {cm!r} is not supported (only 'pinhole')")
    intr = _numbers(_get(c, "intrinsics", where, aliases=("camera_matrix",)), "intrinsics", where, 4)
    res = _numbers(_get(c, "resolution", where), "resolution", where, 2)
    model = str(c.get("distortion_model", "none"))
    coeffs = _numbers(c["distortion_coeffs"], "distortion_coeffs", where) if "distortion_coeffs" in c else []
    if any(r != int(r) for r in res):
        raise CameraModelError(f"{where}: resolution {res} must be whole pixels")
    return _model(where, width=int(res[0]), height=int(res[1]), fx=intr[0], fy=intr[1], cx=intr[2], cy=intr[3],
                  distortion=model, coeffs=tuple(coeffs))


def _pick(cams: dict, which: str | None, where: str, what: str) -> tuple[str, dict]:
    names = [k for k, v in cams.items() if isinstance(v, dict)]
    if which is not None:
        if which not in cams:
            raise CameraModelError(f"{where}: no camera {which!r} in the {what} (has {', '.join(map(str, names))})")
        return which, cams[which]
    if "cam0" in cams:
        return "cam0", cams["cam0"]
    if len(names) == 1:
        return names[0], cams[names[0]]
    raise CameraModelError(f"{where}: {what} holds {len(names)} cameras ({', '.join(map(str, names))}) and no "
                           f"'cam0': name one as FILE.yaml#NAME")


def parse_camera_yaml(text: str, where: str = "<yaml>", camera: str | None = None) -> CameraModel:
    """Parse YAML text (see module doc); ``where`` names the source in errors."""
    d = _yaml_load(text, where)
    if not isinstance(d, dict):
        raise CameraModelError(f"{where}: expected a YAML mapping of camera parameters, got {type(d).__name__}")
    if "image_width" in d or "camera_matrix" in d:
        if camera is not None:
            raise CameraModelError(f"{where}: a single-camera ROS calibration file has no camera {camera!r}")
        return _from_ros(d, where)
    if isinstance(d.get("intrinsics"), dict):  # DSEC cam_to_cam.yaml
        name, c = _pick(d["intrinsics"], camera, where, "'intrinsics' mapping")
        return _from_kalibr_cam(c, f"{where}#{name}")
    cams = {k: v for k, v in d.items() if isinstance(v, dict) and ("intrinsics" in v or "camera_model" in v)}
    if cams or camera is not None:
        name, c = _pick(cams or d, camera, where, "camchain")
        return _from_kalibr_cam(c, f"{where}#{name}")
    if "intrinsics" in d and "resolution" in d:  # a bare Kalibr camera entry
        return _from_kalibr_cam(d, where)
    keys = ", ".join(map(str, list(d)[:8]))
    raise CameraModelError(f"{where}: not a ROS camera_calibration, Kalibr camchain or DSEC cam_to_cam YAML "
                           f"(missing key 'image_width' or 'cam0'; top-level keys: {keys})")


def load_camera_yaml(path: str | Path) -> CameraModel:
    """Read a camera YAML file; ``"FILE.yaml#cam1"`` selects a camera of a camchain."""
    p, which = split_camera_spec(path)
    if not p.exists() and Path(str(path)).exists():
        p, which = Path(str(path)), None
    if not p.is_file():
        raise CameraModelError(f"{p}: camera file not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CameraModelError(f"{p}: cannot read camera file ({exc})") from None
    return parse_camera_yaml(text, str(p), which)
