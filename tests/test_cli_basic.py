"""`evlcal inspect` and `evlcal convert` through the CLI entry point, on native and DSEC files."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest

from evlcal.clients.cli import main
from evlcal.service.camera import CameraModel
from evlcal.service.io import write_native
from evlcal.service.io.native import NativeRecording
from evlcal.service.recording import EventArray, LidarInfo, LidarPoints, MemoryRecording

T0 = 1_700_000_000_000_000_000
CAM = CameraModel(346, 260, 255.3, 254.1, 172.4, 129.6, "plumb_bob", (-0.35, 0.15, 1.2e-3, -6e-4, -0.02))

ROS_YAML = """\
image_width: 640
image_height: 480
camera_matrix: {rows: 3, cols: 3, data: [553.4, 0, 319.7, 0, 553.6, 237.5, 0, 0, 1]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [-0.0857, 0.1616, 0.0011, -0.0003, 0.0]}
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    rng = np.random.default_rng(0)
    # native: 12 345 events over 2 s with a 500 ms gap, 7 scans of 1000 points
    n = 12_345
    t = T0 + np.sort(np.concatenate([rng.integers(0, 700_000_000, n // 2),
                                     rng.integers(1_200_000_000, 2_000_000_000, n - n // 2)]))
    ev = EventArray(rng.integers(0, 346, n), rng.integers(0, 260, n), t, rng.integers(0, 2, n).astype(bool))
    scans = [LidarPoints(rng.normal(0, 3, (1000, 3)), rng.uniform(0, 255, 1000),
                         T0 + s * 100_000_000 + np.sort(rng.integers(0, 100_000_000, 1000)), s) for s in range(7)]
    native = write_native(d / "rec.h5", MemoryRecording(ev, LidarPoints.concatenate(scans), camera=CAM,
                                                         lidar=LidarInfo("livox_avia", "solid_state")))
    # DSEC: 5 000 events over 0.5 s, 40 of them outside a 640x480 sensor
    m = 5000
    tu = np.sort(rng.integers(0, 500_000, m)).astype(np.uint32)
    x = rng.integers(0, 640, m).astype(np.uint16)
    x[::125] = 700
    dsec = d / "events.h5"
    with h5py.File(dsec, "w") as f:
        f["events/x"] = x
        f["events/y"] = rng.integers(0, 480, m).astype(np.uint16)
        f["events/t"] = tu
        f["events/p"] = rng.integers(0, 2, m).astype(np.uint8)
        f["t_offset"] = np.int64(1_650_000_000_000_000)
        f["ms_to_idx"] = np.searchsorted(tu, 1000 * np.arange(tu[-1] // 1000 + 1)).astype(np.uint64)
    cam_yaml = d / "cam.yaml"
    cam_yaml.write_text(ROS_YAML)
    return {"native": native, "dsec": dsec, "yaml": cam_yaml, "dir": d}


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_inspect_native(files, capsys):
    code, out, err = _run(capsys, "inspect", files["native"])
    assert code == 0 and err == ""
    assert "events: 12345" in out
    assert "topic /events  [native]  12345 events" in out and "topic /lidar  [native]  7 scans" in out
    assert "scans: 7, points: 7000" in out
    assert "livox_avia (solid_state)" in out
    assert "camera: 346x260, fx=255.30" in out
    # the 500 ms gap, found on a 10 ms grid
    assert re.search(r"gap: no events for 0\.(49|50)0 s from 17000000007", out), out


def test_inspect_native_json(files, capsys):
    code, out, _ = _run(capsys, "inspect", files["native"], "--json")
    assert code == 0
    d = json.loads(out)
    assert d["events"] == 12345 and d["scans"] == 7 and d["points"] == 7000
    assert d["camera"] == CAM.to_dict()
    assert d["lidar"]["name"] == "livox_avia"


def test_inspect_dsec_with_and_without_camera(files, capsys):
    code, out, _ = _run(capsys, "inspect", files["dsec"])
    assert code == 0
    assert "events: 5000" in out and "scans: 0, points: 0" in out
    assert "topic /events  [dsec]  5000 events" in out
    assert "camera: none" in out and "warning:" in out and "no camera intrinsics" in out
    code, out, _ = _run(capsys, "inspect", files["dsec"], "--camera", files["yaml"], "--json")
    assert code == 0
    d = json.loads(out)
    assert d["events"] == 5000 and d["camera"]["width"] == 640 and d["camera"]["fx"] == 553.4
    t0 = 1_650_000_000_000_000 * 1000
    assert t0 <= d["time_range_ns"][0] < d["time_range_ns"][1] < t0 + 500_000_000


def test_convert_dsec_to_native(files, capsys):
    out_path = files["dir"] / "from_dsec.h5"
    code, out, err = _run(capsys, "convert", files["dsec"], out_path, "--camera", files["yaml"])
    assert code == 0 and err == ""
    assert f"wrote {out_path}" in out
    with NativeRecording(out_path) as rec:
        # the 40 events outside the 640x480 sensor are dropped on the way
        assert rec.event_count == 5000 - 40
        assert rec.camera is not None and rec.camera.width == 640
        with h5py.File(files["dsec"], "r") as f:
            keep = f["events/x"][:] < 640
            t_ref = (f["events/t"][:].astype(np.int64) + int(f["t_offset"][()])) * 1000
        np.testing.assert_array_equal(rec.events().t, t_ref[keep])
    code, out, _ = _run(capsys, "inspect", out_path)
    assert code == 0 and "events: 4960" in out


def test_convert_native_round_trip(files, capsys):
    out_path = files["dir"] / "copy.h5"
    code, out, _ = _run(capsys, "convert", files["native"], out_path)
    assert code == 0
    assert out.strip() == f"wrote {out_path}: 12345 events, 7 scans, 7000 points"
    with NativeRecording(files["native"]) as a, NativeRecording(out_path) as b:
        for c in ("x", "y", "t", "p"):
            np.testing.assert_array_equal(getattr(a.events(), c), getattr(b.events(), c))
        np.testing.assert_array_equal(a.points().xyz, b.points().xyz)


def _one_line_error(code, out, err, *needles):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert str(n) in lines[0], lines[0]
    assert "Traceback" not in err


def test_bad_path(files, capsys):
    missing = files["dir"] / "missing.bag"
    _one_line_error(*_run(capsys, "inspect", missing), missing, "no such file")


def test_unknown_format(files, capsys):
    junk = files["dir"] / "junk.dat"
    junk.write_bytes(b"not a recording at all")
    _one_line_error(*_run(capsys, "inspect", junk), junk, "unknown recording format")
    _one_line_error(*_run(capsys, "convert", junk, files["dir"] / "x.h5"), junk, "unknown recording format")


def test_bad_yaml(files, capsys):
    bad = files["dir"] / "bad.yaml"
    bad.write_text("image_width: 640\ncamera_matrix: {data: [1, 0, 2]}\n")
    _one_line_error(*_run(capsys, "inspect", files["dsec"], "--camera", bad), bad, "image_height")
    broken = files["dir"] / "broken.yaml"
    broken.write_text("cam0: [unclosed\n")
    _one_line_error(*_run(capsys, "inspect", files["native"], "--camera", broken), broken, "not valid YAML")
    _one_line_error(*_run(capsys, "inspect", files["dsec"], "--camera", files["dir"] / "none.yaml"),
                    "none.yaml", "not found")


def test_convert_bad_output_name(files, capsys):
    _one_line_error(*_run(capsys, "convert", files["native"], files["dir"] / "out.bag"), "out.bag", ".h5")
