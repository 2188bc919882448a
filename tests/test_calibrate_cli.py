"""`evlcal calibrate` and `evlcal robustness`: extrinsic input forms, parameter options, exit codes,
the result document against the simulator's truth, and the robustness protocol's starts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evlcal.clients.cli import main
from evlcal.clients.extrinsic_io import matrix_to_quaternion, parse_extrinsic, read_extrinsic, rpy_deg
from evlcal.clients.robustness import deviation, extrinsic_error, perturbed_starts
from evlcal.service.errors import CalibrationError

# the paper's nominal written out by hand: camera z = LiDAR x, camera x = -LiDAR y, camera y = -LiDAR z
NOMINAL = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
# 90 deg about LiDAR z, translation (0.1, -0.2, 0.3): quaternion [cos 45, 0, 0, sin 45]
RZ90 = np.array([[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 0.3], [0.0, 0.0, 0.0, 1.0]])
RESULT_FIELDS = ("T_lidar_camera", "quaternion_wxyz", "translation_m", "covariance", "std_rotation_deg",
                 "std_translation_m", "status", "ppre_px", "ppre_holdout_px", "windows_used", "edge_points",
                 "elapsed_s", "diagnostics")


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return path


def _rot_about(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.radians(deg)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _angle_deg(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


# ----------------------------------------------------------------------------- --init forms

def test_nominal_word_is_the_paper_nominal():
    np.testing.assert_allclose(read_extrinsic("nominal"), NOMINAL, atol=1e-12)
    np.testing.assert_allclose(read_extrinsic("NOMINAL"), NOMINAL, atol=1e-12)


def test_matrix_forms(tmp_path):
    np.testing.assert_allclose(read_extrinsic(_write(tmp_path / "a.json", {"T_lidar_camera": RZ90.tolist()})), RZ90)
    # flat 16 numbers, row-major
    np.testing.assert_allclose(read_extrinsic(_write(tmp_path / "b.json", {"T_lidar_camera": RZ90.ravel().tolist()})),
                               RZ90)
    # a bare matrix
    np.testing.assert_allclose(read_extrinsic(_write(tmp_path / "c.json", RZ90.tolist())), RZ90)
    # a result.json with everything else around it (T_lidar_camera wins over the quaternion)
    doc = {"schema": "evlcal.result/1", "T_lidar_camera": RZ90.tolist(), "quaternion_wxyz": [1, 0, 0, 0],
           "translation_m": [9, 9, 9], "status": "ok", "covariance": np.eye(6).tolist()}
    np.testing.assert_allclose(read_extrinsic(_write(tmp_path / "result.json", doc)), RZ90)


def test_quaternion_form(tmp_path):
    s = np.sqrt(0.5)
    T = read_extrinsic(_write(tmp_path / "q.json", {"quaternion_wxyz": [s, 0, 0, s], "translation_m": [0.1, -0.2, 0.3]}))
    np.testing.assert_allclose(T, RZ90, atol=1e-12)
    # a rounded quaternion is normalised
    T = read_extrinsic(_write(tmp_path / "q2.json", {"quaternion_wxyz": [0.7071, 0, 0, 0.7071],
                                                    "translation_m": [0.1, -0.2, 0.3]}))
    np.testing.assert_allclose(T, RZ90, atol=1e-9)
    np.testing.assert_allclose(matrix_to_quaternion(RZ90[:3, :3]), [s, 0, 0, s], atol=1e-12)


def test_simulator_truth_file_is_accepted(tmp_path):
    from evlcal.clients.simulate import Truth  # noqa: F401  (the truth format's own writer is not needed)

    T = RZ90.copy()
    doc = {"format": "evlcal-sim-truth", "version": 1, "T_lidar_camera": T.tolist(), "times_ns": [0, 1]}
    np.testing.assert_allclose(read_extrinsic(_write(tmp_path / "x.truth.json", doc)), T)


def test_small_rounding_is_projected_onto_so3(tmp_path):
    T = RZ90.copy()
    T[:3, :3] += 2e-4 * np.array([[1, 0, 0], [0, -1, 0], [0, 0, 1]])
    R = read_extrinsic(_write(tmp_path / "r.json", {"T_lidar_camera": T.tolist()}))[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert _angle_deg(R.T @ RZ90[:3, :3]) < 0.05


@pytest.mark.parametrize("doc, words", [
    ({"T_lidar_camera": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, ["'T_lidar_camera'", "9 numbers", "expected 16"]),
    ({"T_lidar_camera": "eye"}, ["'T_lidar_camera'", "'eye'", "not a list of numbers"]),
    ({"T_lidar_camera": (2 * np.eye(4)).tolist()}, ["last row"]),
    ({"T_lidar_camera": [[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, ["not orthonormal"]),
    ({"T_lidar_camera": np.diag([1.0, 1.0, -1.0, 1.0]).tolist()}, ["reflection"]),
    ({"T_lidar_camera": [[float("nan"), 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, ["non-finite"]),
    ({"quaternion_wxyz": [1, 0, 0, 0]}, ["'translation_m' is missing"]),
    ({"translation_m": [0, 0, 0]}, ["'quaternion_wxyz' is missing"]),
    ({"quaternion_wxyz": [2, 0, 0, 0], "translation_m": [0, 0, 0]}, ["not a unit quaternion", "norm 2"]),
    ({"quaternion_wxyz": [1, 0, 0], "translation_m": [0, 0, 0]}, ["'quaternion_wxyz'", "3 numbers", "expected 4"]),
    ({"quaternion_wxyz": [1, 0, 0, 0], "translation_m": [0, 0]}, ["'translation_m'", "2 numbers"]),
    ({"extrinsic": [1, 2]}, ["no extrinsic", "'extrinsic'"]),
    ("nominal", ["expected a JSON object", "str"]),
])
def test_bad_documents_name_file_key_and_value(tmp_path, doc, words):
    path = _write(tmp_path / "bad.json", doc)
    with pytest.raises(CalibrationError) as ei:
        read_extrinsic(path)
    msg = str(ei.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, (w, msg)


def test_bad_files(tmp_path):
    with pytest.raises(CalibrationError, match="no such file.*nominal"):
        read_extrinsic(tmp_path / "missing.json")
    with pytest.raises(CalibrationError, match="is a directory"):
        read_extrinsic(tmp_path)
    (tmp_path / "broken.json").write_text('{"T_lidar_camera": [1, 2,\n')
    with pytest.raises(CalibrationError, match=r"broken.json: not valid JSON .* line 2"):
        read_extrinsic(tmp_path / "broken.json")


def test_rpy_of_the_nominal():
    # R = Rz(yaw) Ry(pitch) Rx(roll) with roll = -90, pitch = 0, yaw = -90 rebuilds the nominal
    np.testing.assert_allclose(rpy_deg(NOMINAL[:3, :3]), [-90.0, 0.0, -90.0], atol=1e-9)
    R = _rot_about([0, 0, 1], 30) @ _rot_about([0, 1, 0], 20) @ _rot_about([1, 0, 0], 10)
    np.testing.assert_allclose(rpy_deg(R), [10, 20, 30], atol=1e-9)


def test_parse_extrinsic_names_the_source():
    with pytest.raises(CalibrationError, match="my source"):
        parse_extrinsic({"nothing": 1}, "my source")


# ----------------------------------------------------------------------------- CLI bad input (exit 2)

def test_cli_bad_init_exits_2_naming_the_file(tmp_path, capsys):
    bad = _write(tmp_path / "init.json", {"quaternion_wxyz": [1, 0, 0, 0]})
    rc = main(["calibrate", str(tmp_path / "whatever.h5"), "--init", str(bad), "--out", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "init.json" in err and "translation_m" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r.json").exists()


def test_cli_bad_params_exit_2(tmp_path, capsys):
    rc = main(["calibrate", str(tmp_path / "x.h5"), "--param", "max_windowz=3", "--out", str(tmp_path / "r.json")])
    assert rc == 2 and "max_windowz" in capsys.readouterr().err
    rc = main(["calibrate", str(tmp_path / "x.h5"), "--param", "max_windows=many", "--out", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "max_windows" in err and "many" in err
    rc = main(["calibrate", str(tmp_path / "x.h5"), "--param", "noequals", "--out", str(tmp_path / "r.json")])
    assert rc == 2 and "KEY=VALUE" in capsys.readouterr().err


def test_cli_missing_recording_exits_2(tmp_path, capsys):
    rc = main(["calibrate", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "nope.h5" in err
    rc = main(["calibrate", "--out", str(tmp_path / "r.json")])
    assert rc == 2 and "INPUT" in capsys.readouterr().err


def test_cli_report_with_remote_is_refused(tmp_path, capsys):
    rc = main(["calibrate", "--remote", "rig1", "--report", str(tmp_path), "--out", str(tmp_path / "r.json")])
    assert rc == 2 and "--report" in capsys.readouterr().err


# ----------------------------------------------------------------------------- robustness starts

def test_perturbed_starts_have_the_asked_size_and_are_seeded():
    C = NOMINAL.copy()
    C[:3, 3] = [0.05, -0.02, 0.01]
    S = perturbed_starts(C, 50, 3.0, 0.2, seed=7)
    assert S.shape == (50, 4, 4)
    for T in S:
        assert _angle_deg(C[:3, :3].T @ T[:3, :3]) == pytest.approx(3.0, abs=1e-9)
        assert np.linalg.norm(T[:3, 3] - C[:3, 3]) == pytest.approx(0.2, abs=1e-12)
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(S, perturbed_starts(C, 50, 3.0, 0.2, seed=7))
    assert not np.allclose(S, perturbed_starts(C, 50, 3.0, 0.2, seed=8))
    # random axes and directions: no preferred one
    dirs = S[:, :3, 3] - C[:3, 3]
    assert np.abs(dirs.mean(axis=0)).max() < 0.08
    with pytest.raises(CalibrationError, match="trials = 0"):
        perturbed_starts(C, 0, 3.0, 0.2)
    with pytest.raises(CalibrationError, match="rot_deg = -1"):
        perturbed_starts(C, 3, -1.0, 0.2)


def test_deviation_and_error_of_a_known_perturbation():
    C = NOMINAL.copy()
    T = C.copy()
    T[:3, :3] = _rot_about([0, 0, 1], 2.0) @ C[:3, :3]  # 2 deg about LiDAR z = yaw
    T[:3, 3] = [0.01, 0.0, -0.03]
    np.testing.assert_allclose(deviation(T, C), [0, 0, 2.0, 0.01, 0.0, -0.03], atol=1e-9)
    e = extrinsic_error(T, C)
    assert e[0] == pytest.approx(2.0, abs=1e-9) and e[1] == pytest.approx(np.hypot(0.01, 0.03), abs=1e-12)
