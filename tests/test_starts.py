"""Restarts from a doubtful best estimate (calibrator step 5b, ``doubt_restarts``).

Ground truth: the simulator's T_lidar_camera on the shared short office recording
(1 s static + 1.5 s motion).  The start is placed where the 10 deg / 0.5 m robustness trials
on the 3 s + 4 s office stall (benchmarks/RESULTS.md): 0.25 deg about camera x and 2.6 cm
along camera y off the truth.  On this short recording that point is no trap (the outer
loop leaves it by itself), so the doubt threshold is set to 0 to make every estimate
doubtful: the restarts must run, be scored on the held-out windows, the one with the lowest
held-out cost must be returned, and it must be at the truth.  Slow (real calibrations): e2e."""

import gtsam
import numpy as np
import pytest

from evlcal.service.calibrator import CalibrateParams, calibrate, prepare


def _err(T_est, T_true):
    E = np.linalg.inv(T_true) @ np.asarray(T_est)
    return np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(E[:3, :3])))), float(np.linalg.norm(E[:3, 3]))


def _valley_start(truth):
    """The truth moved into the rotation-about-camera-x / translation-along-camera-y valley."""
    d = gtsam.Pose3(gtsam.Rot3.Expmap(np.radians([0.25, 0.07, 0.06])), np.array([-0.002, 0.026, 0.005]))
    return truth @ d.matrix()


@pytest.mark.e2e
def test_restarts_from_a_doubtful_best_are_scored_and_reach_the_truth(sim_office):
    rec, G = sim_office.recording, sim_office.truth.T_lidar_camera
    X0 = _valley_start(G)
    r0, t0 = _err(X0, G)
    assert r0 > 0.2 and t0 > 0.02  # outside the robustness tolerance
    prep = prepare(rec)
    # the start alone (no motion rotation / pivot), every estimate doubtful: two restarts at most
    res = calibrate(rec, dict(init=X0.tolist(), motion_rotation=False, motion_translation=False,
                              doubt_holdout_ppre_px=0.0, doubt_restarts=2), prepared=prep)
    diag = res.document["diagnostics"]
    names = [s["start"] for s in diag["starts"]]
    assert names[0] == "start" and names[1] == "restart_1" and len(names) <= 3, names
    assert diag["doubtful"] is True  # nothing scores 0 px held out
    costs = [s["holdout_cost"] for s in diag["starts"]]
    chosen = int(np.argmin(costs))
    np.testing.assert_allclose(res.T_lidar_camera, np.asarray(diag["starts"][chosen]["T_lidar_camera"]), atol=1e-12)
    # every start and restart ended at the truth (short recording: looser than the 0.2 deg)
    for s in diag["starts"]:
        r, t = _err(np.asarray(s["T_lidar_camera"]), G)
        assert r < 0.35 and t < 0.015, (s["start"], r, t)
    r, t = _err(res.T_lidar_camera, G)
    assert r < 0.35 and t < 0.015, (r, t)
    # still doubtful after the restarts: not `ok`, whatever the covariance says
    assert res.status == "ill_conditioned" and "held-out PPRE" in res.document["status_reason"], \
        (res.status, res.document["status_reason"])

    # default threshold: the same start converges to a non-doubtful estimate, no restart runs
    res2 = calibrate(rec, dict(init=X0.tolist(), motion_rotation=False, motion_translation=False), prepared=prep)
    d2 = res2.document["diagnostics"]
    assert res2.status == "ok", res2.document["status_reason"]
    assert [s["start"] for s in d2["starts"]] == ["start"]
    assert d2["doubtful"] is False and res2.document["ppre_holdout_px"] <= CalibrateParams().doubt_holdout_ppre_px
    r, t = _err(res2.T_lidar_camera, G)
    assert r < 0.35 and t < 0.015, (r, t)


@pytest.mark.e2e
def test_robustness_trial_range_and_start_accounting(sim_office_file, tmp_path):
    """``--trial-range`` runs a slice of the seeded starts, numbered as in the full set; each
    trial records the starts its calibration ran and its CPU time, the summary counts them."""
    import json

    from evlcal.clients.cli import main
    from evlcal.clients.extrinsic_io import read_extrinsic
    from evlcal.clients.robustness import perturbed_starts

    path, truth_path = sim_office_file
    out = tmp_path / "rob"
    main(["robustness", str(path), "--trials", "3", "--trial-range", "1:2", "--rot-deg", "1", "--trans-m", "0.05",
          "--seed", "4", "--truth", str(truth_path), "--out", str(out), "--quiet",
          "--param", "max_windows=6", "--param", "max_rounds=1", "--param", "gates_px=[12]"])
    doc = json.loads((out / "trials.json").read_text())
    assert doc["trial_range"] == [1, 2] and [t["trial"] for t in doc["trials"]] == [1]
    expected = perturbed_starts(read_extrinsic("nominal"), 3, 1.0, 0.05, 4)[1]
    np.testing.assert_allclose(np.asarray(doc["trials"][0]["start"]), expected, atol=1e-12)
    tr, summ = doc["trials"][0], doc["summary"]
    assert tr["cpu_s"] > 0 and summ["cpu_s_median"] == pytest.approx(tr["cpu_s"])
    if tr["result"] is not None:
        assert tr["starts_run"] and set(tr["starts_run"]) <= {"start", "motion_translation", "restart_1", "restart_2"}
        assert summ["trials_with_extra_starts"] == int(len(tr["starts_run"]) > 1)
        assert summ["trials_with_restarts"] == int(any(n.startswith("restart") for n in tr["starts_run"]))
    # a slice outside the seeded set is bad input (exit 2), before any calibration
    assert main(["robustness", str(path), "--trials", "3", "--trial-range", "2:5", "--out", str(tmp_path / "bad"),
                 "--quiet"]) == 2
