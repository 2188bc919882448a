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


# ----------------------------------------------------------------------------- end to end (simulator)

@pytest.fixture(scope="module")
def cli_run(sim_office_file, tmp_path_factory):
    from calib_run import calibrated_run

    return calibrated_run(sim_office_file, tmp_path_factory)


@pytest.mark.e2e
def test_calibrate_writes_every_field_and_exit_code_matches_status(cli_run):
    doc = cli_run.doc
    for key in RESULT_FIELDS:
        assert key in doc, key
    assert doc["status"] in ("ok", "ill_conditioned", "failed")
    assert cli_run.rc == {"ok": 0, "ill_conditioned": 3, "failed": 4}[doc["status"]], (cli_run.rc, cli_run.err[-2000:])
    T = np.asarray(doc["T_lidar_camera"])
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[:3, 3], doc["translation_m"], atol=1e-12)
    # the quaternion is the matrix's rotation (checked through an independent rebuild)
    w, x, y, z = doc["quaternion_wxyz"]
    Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                   [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                   [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(Rq, T[:3, :3], atol=1e-9)
    cov = np.asarray(doc["covariance"])
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)
    np.testing.assert_allclose(doc["std_rotation_deg"], np.degrees(np.sqrt(np.diag(cov)[:3])), rtol=1e-9)
    np.testing.assert_allclose(doc["std_translation_m"], np.sqrt(np.diag(cov)[3:]), rtol=1e-9)
    assert doc["windows_used"] >= 5 and doc["edge_points"] >= 50 and doc["elapsed_s"] > 0
    assert 0 < doc["ppre_px"] < 3 and (doc["ppre_holdout_px"] is None or 0 < doc["ppre_holdout_px"] < 3)
    # the summary on stdout names the status, the translation and the held-out error
    assert f"status: {doc['status']}" in cli_run.out
    assert "held out" in cli_run.out and "weak directions" in cli_run.out
    assert f"{T[0, 3]:+.4f}" in cli_run.out
    # a progress bar went to stderr
    assert "calibrate" in cli_run.err and "%" in cli_run.err


@pytest.mark.e2e
def test_calibrate_converges_near_the_truth(cli_run):
    T = np.asarray(cli_run.doc["T_lidar_camera"])
    e_start = extrinsic_error(cli_run.start, cli_run.truth)
    assert e_start[0] == pytest.approx(2.0, abs=1e-6) and e_start[1] == pytest.approx(0.10, abs=1e-9)
    e = extrinsic_error(T, cli_run.truth)
    assert e[0] < 0.5 and e[1] < 0.05, e


@pytest.mark.e2e
def test_result_json_is_accepted_as_init(cli_run):
    T = read_extrinsic(cli_run.result_path)
    np.testing.assert_allclose(T, np.asarray(cli_run.doc["T_lidar_camera"]), atol=1e-9)


@pytest.mark.e2e
def test_robustness_runs_and_writes_its_files(sim_office_file, tmp_path, capsys):
    import cv2

    path, truth_path = sim_office_file
    out = tmp_path / "rob"
    rc = main(["robustness", str(path), "--trials", "2", "--rot-deg", "1", "--trans-m", "0.05", "--seed", "4",
               "--truth", str(truth_path), "--out", str(out), "--quiet",
               "--param", "max_windows=6", "--param", "max_rounds=1", "--param", "gates_px=[12]"])
    printed = capsys.readouterr().out
    doc = json.loads((out / "trials.json").read_text())
    assert doc["schema"] == "evlcal.robustness/1" and len(doc["trials"]) == 2
    from evlcal.clients.simulate import Truth

    truth = Truth.load(truth_path).T_lidar_camera
    for tr in doc["trials"]:
        S = np.asarray(tr["start"])
        # starts: 1 deg / 5 cm from the nominal (the default centre)
        assert _angle_deg(NOMINAL[:3, :3].T @ S[:3, :3]) == pytest.approx(1.0, abs=1e-9)
        assert np.linalg.norm(S[:3, 3]) == pytest.approx(0.05, abs=1e-12)
        if tr["result"] is not None:
            e = extrinsic_error(tr["result"], truth)
            assert tr["error_deg"] == pytest.approx(e[0], abs=1e-9) and tr["error_m"] == pytest.approx(e[1], abs=1e-12)
            assert tr["within_tolerance"] == (e[0] <= 0.2 and e[1] <= 0.02)
    n_within = sum(1 for tr in doc["trials"] if tr.get("within_tolerance"))
    assert doc["summary"]["within_tolerance"] == n_within
    assert f"within 0.2 deg / 0.02 m of the truth: {n_within} of 2" in printed
    assert "spread" in printed or doc["summary"]["with_result"] == 0
    all_ok = n_within == 2
    assert rc == (0 if all_ok else 4)
    img = cv2.imread(str(out / "robustness.png"))
    assert img is not None and img.shape[0] >= 500 and img.shape[1] >= 1000
    # grey start dots and orange/red result dots are drawn
    grey = np.all(img == (160, 160, 160), axis=2).sum()
    coloured = (np.all(img == (0, 140, 255), axis=2) | np.all(img == (40, 40, 220), axis=2)).sum()
    assert grey > 100 and coloured > 100


def test_rotation_log_inverts_exp_up_to_pi():
    from evlcal.clients.extrinsic_io import rotation_exp, rotation_log

    rng = np.random.default_rng(2)
    for th in (0.0, 1e-8, 0.3, 2.0, np.pi - 1e-4, np.pi - 1e-7):
        a = rng.normal(size=3)
        w = th * a / np.linalg.norm(a)
        R = rotation_exp(w)
        np.testing.assert_allclose(R, _rot_about(a, np.degrees(th)), atol=1e-12)
        np.testing.assert_allclose(rotation_exp(rotation_log(R)), R, atol=1e-6)


# ----------------------------------------------------------------------------- --remote (a fake engine)

def test_remote_calibrate_writes_the_service_result(tmp_path, capsys):
    import uuid

    from zenoh_helpers import free_port
    import zenoh

    from evlcal.clients.extrinsic_io import rotation_exp
    from evlcal.clients.zenoh_config import loopback_config
    from evlcal.service.node import ServiceNode

    seen = {}

    def engine(recording, params, progress):
        seen.update(params)
        progress(0.5, "half way")
        v = np.asarray(params["initial"], float)
        T = np.eye(4)
        T[:3, :3] = rotation_exp(v[:3])
        T[:3, 3] = v[3:]
        return {"schema": "evlcal.result/1", "T_lidar_camera": T.tolist(), "quaternion_wxyz": [1, 0, 0, 0],
                "translation_m": v[3:].tolist(), "covariance": np.eye(6).tolist(), "std_rotation_deg": [1, 1, 1],
                "std_translation_m": [0.1, 0.1, 0.1], "status": "ill_conditioned", "ppre_px": 0.5,
                "ppre_holdout_px": None, "windows_used": 3, "windows_holdout": 0, "edge_points": 99,
                "elapsed_s": 0.1, "observability": {"weak_directions": [
                    {"name": "translation along camera z", "rotation_deg": 0.0, "translation_m": 0.3}]}}

    engine.PARAMETERS = {"max_windows": (int, None, "at most this many windows")}  # beside the node's 'initial'
    ns = f"t{uuid.uuid4().hex[:8]}"
    port = free_port()
    init = _write(tmp_path / "init.json", {"T_lidar_camera": RZ90.tolist()})
    srv = zenoh.open(loopback_config(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        with ServiceNode(srv, namespace=ns, engine=engine):
            rc = main(["calibrate", "--remote", "rig7", "--namespace", ns, "--connect", f"tcp/127.0.0.1:{port}",
                       "--init", str(init), "--param", "max_windows=5", "--out", str(tmp_path / "r.json"),
                       "--quiet", "--timeout", "30"])
    finally:
        srv.close()
    cap = capsys.readouterr()
    out = cap.out
    assert rc == 3, cap.err
    assert seen["max_windows"] == 5
    np.testing.assert_allclose(rotation_exp(np.asarray(seen["initial"][:3])), RZ90[:3, :3], atol=1e-12)
    np.testing.assert_allclose(seen["initial"][3:], RZ90[:3, 3], atol=1e-12)
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["source"] == "remote:rig7" and doc["status"] == "ill_conditioned"
    np.testing.assert_allclose(doc["T_lidar_camera"], RZ90, atol=1e-12)
    assert "translation along camera z" in out and "status: ill_conditioned" in out


def test_summary_of_a_failed_result_says_why():
    from evlcal.clients.commands.cmd_calibrate import EXIT, summary_lines

    doc = {"T_lidar_camera": NOMINAL.tolist(), "status": "failed", "std_rotation_deg": [0.1] * 3,
           "status_reason": "the refinement made the held-out windows worse; the start extrinsic is returned",
           "std_translation_m": [0.01] * 3, "ppre_px": 2.0, "ppre_holdout_px": 2.5, "windows_used": 4,
           "windows_holdout": 1, "edge_points": 10, "elapsed_s": 1.0, "observability": {"weak_directions": []}}
    text = "\n".join(summary_lines(doc))
    assert "why failed: the refinement made the held-out windows worse" in text
    assert "rpy [-90.000 +0.000 -90.000] deg" in text
    assert EXIT == {"ok": 0, "ill_conditioned": 3, "failed": 4}
    assert "event edges" not in text  # no diagnostics, no line
    # the event offsets estimated with X: dark_side_px < 0 is an event edge on the dark side
    doc["diagnostics"] = {"event_lag_px": 0.31, "dark_side_px": -0.12}
    assert "event edges: 0.31 px behind the moving edge, 0.12 px towards its dark side" in summary_lines(doc)
    doc["diagnostics"]["dark_side_px"] = 0.0
    assert "event edges: 0.31 px behind the moving edge, dark side not estimated" in summary_lines(doc)
