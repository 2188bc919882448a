"""CameraModel against OpenCV and against itself (round trips over every pixel), and camera YAML loading."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from evlcal.service.camera import CameraModel
from evlcal.service.errors import CameraModelError
from evlcal.service.io.camera_yaml import load_camera_yaml, parse_camera_yaml

W, H = 346, 260

# DAVIS346-like lens: strong barrel distortion, small tangential terms, a k3.
PLUMB = dict(width=W, height=H, fx=255.3, fy=254.1, cx=172.4, cy=129.6, distortion="plumb_bob",
             coeffs=(-0.35, 0.15, 1.2e-3, -6e-4, -0.02))
# Fisheye lens (OpenCV fisheye / Kalibr equidistant).
EQUI = dict(width=W, height=H, fx=180.2, fy=180.9, cx=173.3, cy=130.2, distortion="equidistant",
            coeffs=(-0.021, 0.012, -0.0041, 0.0009))


def _all_pixels(width=W, height=H):
    ys, xs = np.mgrid[0:height, 0:width]
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)


def _cv_project(cam: CameraModel, pts: np.ndarray) -> np.ndarray:
    obj = pts.reshape(-1, 1, 3).astype(np.float64)
    r = np.zeros(3)
    if cam.distortion == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(obj, r, r, cam.K, cam.D)
    else:
        uv, _ = cv2.projectPoints(obj, r, r, cam.K, cam.D)
    return uv.reshape(-1, 2)


@pytest.fixture(params=["plumb_bob", "equidistant"])
def cam(request):
    return CameraModel(**(PLUMB if request.param == "plumb_bob" else EQUI))


def test_round_trip_every_pixel(cam):
    uv = _all_pixels()
    rays = cam.unproject(uv)
    assert rays.shape == (W * H, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    # points at different depths along the rays project back onto the same pixel
    depth = np.linspace(0.3, 40.0, rays.shape[0])[:, None]
    back, front = cam.project(rays * depth)
    assert front.all()
    err = np.abs(back - uv).max()
    assert err < 1e-6, f"round-trip error {err} px"


def test_round_trip_subpixel(cam):
    rng = np.random.default_rng(3)
    uv = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], size=(20000, 2))
    back, _ = cam.project(cam.unproject(uv))
    assert np.abs(back - uv).max() < 1e-6


def test_projection_matches_opencv(cam):
    rng = np.random.default_rng(7)
    # every pixel's ray at random depths, plus random points over a wide cone in front of the camera
    rays = cam.unproject(_all_pixels())
    p1 = rays * rng.uniform(0.2, 30.0, size=(rays.shape[0], 1))
    p2 = np.column_stack([rng.uniform(-1, 1, 5000), rng.uniform(-0.8, 0.8, 5000), rng.uniform(0.9, 5, 5000)])
    for pts in (p1, p2):
        ours, front = cam.project(pts)
        assert front.all()
        ref = _cv_project(cam, pts)
        err = np.abs(ours - ref).max()
        assert err < 1e-6, f"{cam.distortion}: differs from OpenCV by {err} px"


def test_undistortion_matches_opencv_iterative(cam):
    # OpenCV's iterative undistortion, run to convergence, agrees with our Newton solution
    uv = np.ascontiguousarray(_all_pixels()[::7])
    if cam.distortion == "equidistant":
        ref = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.D,
                                          criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14))
    else:
        ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.D, None, None, None,
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14))
    xn = cam.pixels_to_normalized(uv)
    assert np.abs(xn - ref.reshape(-1, 2)).max() * cam.fx < 1e-6


def test_bearing_lut_equals_unproject(cam):
    uv = _all_pixels()
    x = uv[:, 0].astype(np.uint16)
    y = uv[:, 1].astype(np.uint16)
    np.testing.assert_allclose(cam.event_bearings(x, y), cam.unproject(uv), rtol=0, atol=1e-15)
    np.testing.assert_allclose(cam.event_normalized(x, y), cam.pixels_to_normalized(uv), rtol=0, atol=1e-15)
    # random order and repeats are looked up, not positional
    rng = np.random.default_rng(0)
    xs = rng.integers(0, W, 1000).astype(np.uint16)
    ys = rng.integers(0, H, 1000).astype(np.uint16)
    np.testing.assert_allclose(cam.event_bearings(xs, ys), cam.unproject(np.column_stack([xs, ys])), atol=1e-15)


def test_undistorted_pixels_are_ideal_pinhole(cam):
    pts = np.array([[0.1, -0.2, 2.0], [0.0, 0.0, 1.0], [-0.5, 0.3, 3.0]])
    xn = pts[:, :2] / pts[:, 2:]
    ideal = (cam.K @ (pts / pts[:, 2:]).T).T[:, :2]
    np.testing.assert_allclose(cam.undistorted_pixels(xn), ideal, atol=1e-12)
    # and the raw pixel of the same point undistorts to the same ideal pixel
    raw, _ = cam.project(pts)
    np.testing.assert_allclose(cam.undistorted_pixels(cam.pixels_to_normalized(raw)), ideal, atol=1e-8)


def test_no_distortion_is_pinhole():
    cam = CameraModel(W, H, 200.0, 210.0, 170.0, 130.0)
    pts = np.array([[1.0, 2.0, 4.0], [-0.3, 0.1, 0.5]])
    uv, front = cam.project(pts)
    np.testing.assert_allclose(uv, [[200 * 0.25 + 170, 210 * 0.5 + 130], [200 * -0.6 + 170, 210 * 0.2 + 130]])
    assert front.all()


def test_points_behind_camera_are_flagged(cam):
    _, front = cam.project(np.array([[0.0, 0.0, -1.0], [0.1, 0.1, 0.0], [0.0, 0.0, 2.0]]))
    assert front.tolist() == [False, False, True]


def test_radtan_alias_and_dict_round_trip():
    c = CameraModel(W, H, 250, 250, 173, 130, "radtan", (-0.3, 0.1, 0.001, 0.002))
    assert c.distortion == "plumb_bob" and c.coeffs == (-0.3, 0.1, 0.001, 0.002, 0.0)
    assert CameraModel.from_dict(c.to_dict()) == c


@pytest.mark.parametrize("kwargs, needle", [
    (dict(fx=-250.0), "-250"),
    (dict(fy=0.0), "fy=0.0"),
    (dict(cx=float("nan")), "nan"),
    (dict(width=0), "0x260"),
    (dict(height=70000), "70000"),
    (dict(width="wide"), "'wide'"),
    (dict(fx="abc"), "'abc'"),
    (dict(distortion="rational_polynomial"), "rational_polynomial"),
    (dict(distortion="banana"), "banana"),
    (dict(coeffs=(0.1, 0.2, 0.3)), "3 values"),
    (dict(coeffs=(0.1, float("inf"), 0, 0)), "inf"),
    (dict(distortion="equidistant", coeffs=(0.1, 0.2, 0.3, 0.4, 0.5)), "5 values"),
    (dict(distortion="none", coeffs=(0.1,)), "0.1"),
])
def test_invalid_parameters_name_the_value(kwargs, needle):
    args = dict(PLUMB)
    args.update(kwargs)
    with pytest.raises(CameraModelError) as exc:
        CameraModel(**args)
    assert needle in str(exc.value)


def test_missing_dict_field_names_it():
    d = CameraModel(**PLUMB).to_dict()
    del d["cy"]
    with pytest.raises(CameraModelError, match="'cy'"):
        CameraModel.from_dict(d)


# ---- YAML loaders ---------------------------------------------------------------------------------------------

ROS_YAML = """\
image_width: 346
image_height: 260
camera_name: davis
camera_matrix:
  rows: 3
  cols: 3
  data: [255.3, 0, 172.4, 0, 254.1, 129.6, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.35, 0.15, 0.0012, -0.0006, -0.02]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [200, 0, 170, 0, 0, 200, 130, 0, 0, 0, 1, 0]
"""

KALIBR_YAML = """\
cam0:
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.021, 0.012, -0.0041, 0.0009]
  distortion_model: equidistant
  intrinsics: [180.2, 180.9, 173.3, 130.2]
  resolution: [346, 260]
  rostopic: /dvs/events
cam1:
  T_cn_cnm1:
  - [1.0, 0.0, 0.0, 0.1]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [0]
  camera_model: pinhole
  distortion_coeffs: [-0.35, 0.15, 0.0012, -0.0006]
  distortion_model: radtan
  intrinsics: [600.0, 601.0, 320.5, 240.5]
  resolution: [640, 480]
  rostopic: /camera/image_raw
"""

DSEC_YAML = """\
intrinsics:
  camRect0:
    camera_matrix: [569.7, 569.7, 335.0, 221.7]
    resolution: [640, 480]
  cam0:
    camera_matrix: [553.4, 553.6, 319.7, 237.5]
    distortion_coeffs: [-0.0857, 0.1616, 0.0011, -0.0003]
    distortion_model: plumb_bob
    resolution: [640, 480]
extrinsics:
  T_10: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
"""

OPENCV_YAML = """\
%YAML:1.0
---
image_width: 346
image_height: 260
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 255.3, 0., 172.4, 0., 254.1, 129.6, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.35, 0.15, 0.0012, -0.0006, -0.02 ]
"""


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_ros_yaml(tmp_path):
    cam = load_camera_yaml(_write(tmp_path, "davis.yaml", ROS_YAML))
    assert cam == CameraModel(**PLUMB)


def test_opencv_filestorage_yaml(tmp_path):
    cam = load_camera_yaml(_write(tmp_path, "cv.yaml", OPENCV_YAML))
    assert cam == CameraModel(**PLUMB)


def test_kalibr_camchain_default_and_selected(tmp_path):
    p = _write(tmp_path, "camchain.yaml", KALIBR_YAML)
    assert load_camera_yaml(p) == CameraModel(**EQUI)
    cam1 = load_camera_yaml(f"{p}#cam1")
    assert cam1 == CameraModel(640, 480, 600.0, 601.0, 320.5, 240.5, "plumb_bob", (-0.35, 0.15, 0.0012, -0.0006, 0.0))
    with pytest.raises(CameraModelError, match=r"cam7.*cam0, cam1"):
        load_camera_yaml(f"{p}#cam7")


def test_kalibr_single_camera_not_named_cam0(tmp_path):
    text = KALIBR_YAML.split("cam1:")[0].replace("cam0:", "event_cam:")
    assert load_camera_yaml(_write(tmp_path, "one.yaml", text)) == CameraModel(**EQUI)


def test_kalibr_two_cameras_without_cam0_must_be_named(tmp_path):
    text = KALIBR_YAML.replace("cam0:", "left:").replace("cam1:", "right:")
    p = _write(tmp_path, "two.yaml", text)
    with pytest.raises(CameraModelError, match=r"2 cameras.*left, right"):
        load_camera_yaml(p)
    assert load_camera_yaml(f"{p}#right").width == 640


def test_dsec_cam_to_cam(tmp_path):
    p = _write(tmp_path, "cam_to_cam.yaml", DSEC_YAML)
    cam = load_camera_yaml(p)
    assert cam == CameraModel(640, 480, 553.4, 553.6, 319.7, 237.5, "plumb_bob", (-0.0857, 0.1616, 0.0011, -0.0003))
    rect = load_camera_yaml(f"{p}#camRect0")
    assert rect.distortion == "none" and rect.fx == 569.7


@pytest.mark.parametrize("text, needle", [
    (ROS_YAML.replace("image_height: 260\n", ""), "'image_height'"),
    (ROS_YAML.replace("  data: [255.3, 0, 172.4, 0, 254.1, 129.6, 0, 0, 1]", "  data: [255.3, 0, 172.4]"),
     "9 values, got 3"),
    (ROS_YAML.replace("254.1", "oops"), "'oops'"),
    (ROS_YAML.replace("plumb_bob", "rational_polynomial"), "rational_polynomial"),
    (ROS_YAML.replace("-0.35, ", "").replace("cols: 5", "cols: 4").replace(", -0.02]", "]"), "3 values"),
    (KALIBR_YAML.replace("  intrinsics: [180.2, 180.9, 173.3, 130.2]\n", "", 1), "#cam0: missing key 'intrinsics'"),
    (KALIBR_YAML.replace("resolution: [346, 260]", "resolution: [346]"), "'resolution' must have 2 values"),
    (KALIBR_YAML.replace("camera_model: pinhole", "camera_model: omni", 1), "'omni'"),
    (KALIBR_YAML.replace("180.2", "-180.2"), "-180.2"),
    ("foo: [1, 2\n", "not valid YAML"),
    ("just a string\n", "expected a YAML mapping"),
    ("something: else\nother: 3\n", "top-level keys: something, other"),
])
def test_bad_yaml_names_file_and_key(tmp_path, text, needle):
    p = _write(tmp_path, "bad.yaml", text)
    with pytest.raises(CameraModelError) as exc:
        load_camera_yaml(p)
    msg = str(exc.value)
    assert str(p) in msg and needle in msg, msg


def test_missing_yaml_file(tmp_path):
    with pytest.raises(CameraModelError, match="nope.yaml: camera file not found"):
        load_camera_yaml(tmp_path / "nope.yaml")


def test_parse_camera_yaml_text():
    assert parse_camera_yaml(ROS_YAML, "inline") == CameraModel(**PLUMB)


def test_fold_over_points_are_not_valid_projections():
    """Far off-axis points whose distortion polynomial folds back must not count as projected."""
    cam = CameraModel(**PLUMB)
    # s = r^2 = 6: radial factor 1 - 0.35*6 + 0.15*36 - 0.02*216 < 0 -> mirrored next to the principal point
    uv, ok = cam.project(np.array([[2.45, 0.0, 1.0], [0.3, 0.2, 1.0]]))
    assert cam.in_image(uv)[0], "the folded point really lands in the image"
    assert ok.tolist() == [False, True]
    # ground truth: along a ray fan, the distorted radius increases exactly over the valid set
    r = np.linspace(0.0, 3.0, 30001)[1:]
    for ang in np.linspace(0, 2 * np.pi, 16, endpoint=False):
        pts = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.ones_like(r)])
        uv, ok = cam.project(pts)
        rd = np.hypot(uv[:, 0] - cam.cx, (uv[:, 1] - cam.cy) * cam.fx / cam.fy)
        grows = np.diff(rd) > 0
        fold = np.flatnonzero(~grows)[0]          # where the distorted radius stops increasing
        last_valid = np.flatnonzero(ok).max()
        assert ok[: last_valid + 1].all() and not ok[last_valid + 1:].any()
        assert last_valid < fold                  # nothing past the fold is valid ...
        assert r[last_valid] ** 2 > 0.9 * r[fold] ** 2  # ... and little before it is lost
        assert r[last_valid] ** 2 > 3.0           # far beyond the image corner (r^2 ~ 1.1)
    # a fisheye model without a fold keeps every point in front; behind stays invalid
    eq = CameraModel(**EQUI)
    _, ok = eq.project(np.array([[50.0, 0.0, 1.0], [0.0, 0.0, -1.0]]))
    assert ok.tolist() == [True, False]
