"""The calibration engine end to end on the shared simulated office recording.

Ground truth: the simulator's T_lidar_camera.  Slow (a real calibration): e2e."""

import json

import gtsam
import numpy as np
import pytest

from evlcal.service.calibrator import CalibrateParams, calibrate, nominal_extrinsic, service_engine
from evlcal.service.errors import CalibrationError


def _err(T_est, T_true):
    E = np.linalg.inv(T_true) @ np.asarray(T_est)
    e = np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(E[:3, :3])), E[:3, 3]])
    return np.degrees(np.linalg.norm(e[:3])), np.linalg.norm(e[3:]), e


@pytest.fixture(scope="module")
def office_results(sim_office):
    from evlcal.service.calibrator import prepare

    rec = sim_office.recording
    prep = prepare(rec)
    joint = calibrate(rec, None, prepared=prep)
    return joint, prep


@pytest.mark.e2e
def test_joint_calibration_from_the_nominal_is_accurate(sim_office, office_results):
    joint, _ = office_results
    X = sim_office.truth.T_lidar_camera
    r0, t0, _ = _err(nominal_extrinsic(), X)
    r, t, e = _err(joint.T_lidar_camera, X)
    assert r0 > 1.0 and t0 > 0.03  # the start is really off
    assert joint.status == "ok"
    # a 1.5 s motion stage: looser than the median-over-seeds target (0.1 deg / 1 cm)
    assert r < 0.35 and t < 0.015, (r, t)


@pytest.mark.e2e
def test_prepared_stages_are_reused_and_checked(sim_office, office_results):
    joint, prep = office_results
    rec = sim_office.recording
    # a second start on the same prepared data: 10 deg / 0.5 m off the nominal
    start = nominal_extrinsic() @ gtsam.Pose3(gtsam.Rot3.Expmap(np.radians(10.0) * np.array([0.6, -0.64, 0.48])),
                                              np.array([0.3, -0.2, 0.346])).matrix()
    far = calibrate(rec, CalibrateParams(init=start.tolist()), prepared=prep)
    r, t, _ = _err(far.T_lidar_camera, sim_office.truth.T_lidar_camera)
    assert far.document["diagnostics"]["timings_s"]["static_stage_s"] == prep.timings["static_stage_s"]
    assert r < 0.35 and t < 0.02, (r, t)
    with pytest.raises(CalibrationError, match="max_windows"):
        calibrate(rec, CalibrateParams(max_windows=7), prepared=prep)


@pytest.mark.e2e
def test_result_document_is_complete_strict_json_and_honest(sim_office, office_results):
    joint, _ = office_results
    doc = joint.document
    text = json.dumps(doc, allow_nan=False)  # no NaN anywhere
    for key in ("schema", "T_lidar_camera", "quaternion_wxyz", "translation_m", "covariance", "std_rotation_deg",
                "std_translation_m", "status", "ppre_px", "ppre_holdout_px", "windows_used", "edge_points",
                "elapsed_s", "diagnostics", "observability"):
        assert key in doc, key
    assert len(text) > 1000
    C = np.asarray(doc["covariance"])
    assert C.shape == (6, 6) and np.all(np.linalg.eigvalsh(C) > 0)
    np.testing.assert_allclose(np.degrees(np.sqrt(np.diag(C)[:3])), doc["std_rotation_deg"], rtol=1e-9)
    # the held-out windows are scored, and the fit improved them over the start
    h = doc["diagnostics"]["holdout"]
    assert doc["windows_holdout"] > 0 and h["cost_end"] < h["cost_start"]
    # honest within a loose band on one recording: the error is not many sigmas away
    _, _, e = _err(doc["T_lidar_camera"], sim_office.truth.T_lidar_camera)
    assert e @ np.linalg.solve(C, e) < 25.0


def test_parameters_are_checked_by_name_and_type():
    with pytest.raises(CalibrationError, match="bogus"):
        CalibrateParams.from_dict({"bogus": 1})
    with pytest.raises(CalibrationError, match="'starts' = 'two'"):
        CalibrateParams.from_dict({"starts": "two"})
    p = CalibrateParams.from_dict({"starts": 2, "gates_px": [5, 3], "window_duration_ns": 20_000_000})
    assert p.starts == 2 and p.gates_px == (5.0, 3.0) and p.window_duration_ns == 20_000_000


def test_a_recording_without_camera_is_refused_clearly(sim_office):
    from evlcal.service.recording import MemoryRecording

    rec = MemoryRecording(sim_office.recording.all_events[:1000], sim_office.recording.all_points[:1000])
    with pytest.raises(CalibrationError, match="no camera intrinsics"):
        service_engine(rec, {}, lambda f, m: None)
