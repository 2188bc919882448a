"""Issue 7 on several simulated recordings: accuracy over seeds and presets, the honesty of the
covariance (NEES over seeds), and the textureless preset coming out ``ill_conditioned``.

Ground truth: each simulation's ``T_lidar_camera``.  The issue's accuracy target, and the joint
graph against the paper's pipeline, are checked on 3 s static + 4 s motion recordings (Livox Avia, office and lab, seeds 0-1); the test suite's short
ones (1 s + 1.5 s) are checked against what they reach, and carry the covariance test.  Slow: e2e."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from evlcal.service.calibrator import calibrate

RUNS = [("office", 0), ("office", 1), ("lab", 0), ("lab", 1)]
# seeds the covariance's constants (service/covariance.py) were not fitted on: they were fitted on
# seeds 0-1 of office and lab, at these lengths and at 3 s + 4 s
HELD_OUT = [("office", 2), ("office", 3), ("lab", 2), ("lab", 3)]
LONG_RUNS = [("office", 0), ("office", 1), ("lab", 0), ("lab", 1)]
SHORT, LONG = (1.0, 1.5), (3.0, 4.0)  # static, motion (s)


def _kwargs(scene, seed, length=SHORT):
    return dict(scene=scene, seed=seed, static_s=length[0], motion_s=length[1], lidar="avia")


# pre-simulated (conftest), two at a time
SIMULATIONS = {"seed_results": [_kwargs(*r) for r in RUNS], "held_out_results": [_kwargs(*r) for r in HELD_OUT],
               "long_results": [_kwargs(*r, LONG) for r in LONG_RUNS],
               "long_baseline": [_kwargs(*r, LONG) for r in LONG_RUNS], "textureless": [_kwargs("textureless", 0)]}


def _simulation(request, scene, seed, length=SHORT):
    from conftest import _cache_dir

    from evlcal.clients.simulate.cache import cached_simulation

    return cached_simulation(_cache_dir(request), **_kwargs(scene, seed, length))


def _error(doc, truth):
    """Error of X in its tangent space [rot (rad), trans (m)], right perturbation (the covariance's)."""
    E = np.linalg.inv(truth) @ np.asarray(doc["T_lidar_camera"])
    return np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(E[:3, :3])), E[:3, 3]])


def _results(request, runs, length=SHORT):
    out = []
    for scene, seed in runs:
        sim = _simulation(request, scene, seed, length)
        doc = calibrate(sim.recording).document
        out.append((scene, seed, doc, _error(doc, np.asarray(sim.truth.T_lidar_camera))))
    return out


@pytest.fixture(scope="module")
def seed_results(request):
    return _results(request, RUNS)


@pytest.fixture(scope="module")
def held_out_results(request):
    return _results(request, HELD_OUT)


@pytest.fixture(scope="module")
def long_results(request):
    return _results(request, LONG_RUNS, LONG)


@pytest.fixture(scope="module")
def long_baseline(request):
    """The 3 s + 4 s recordings through the paper's pipeline (``joint=false``: edge factors only,
    L_k fixed, no re-deskew, no event lag or dark-side offset)."""
    out = []
    for scene, seed in LONG_RUNS:
        sim = _simulation(request, scene, seed, LONG)
        doc = calibrate(sim.recording, {"joint": False}).document
        out.append((scene, seed, doc, _error(doc, np.asarray(sim.truth.T_lidar_camera))))
    return out


@pytest.fixture(scope="module")
def textureless(request):
    return _simulation(request, "textureless", 0)


def _errors(results):
    rot = np.array([np.degrees(np.linalg.norm(e[:3])) for *_, e in results])
    trans = np.array([np.linalg.norm(e[3:]) for *_, e in results])
    return rot, trans


@pytest.mark.e2e
def test_accuracy_over_seeds_and_presets_meets_the_issue_target(long_results):
    """Issue 7's target, median over seeds and presets <= 0.1 deg / 1 cm, on 3 s + 4 s recordings.
    Measured (bench_accuracy.py, 4e3cd9a, lag only): median 0.070 deg / 0.49 cm, worst 0.081 / 0.57; with
    the dark-side offset on by default (1c21581): 0.058 / 0.29, worst 0.078 / 0.68."""
    rot, trans = _errors(long_results)
    assert all(doc["status"] == "ok" for _, _, doc, _ in long_results), [d["status"] for *_, d, _ in long_results]
    assert np.median(rot) <= 0.1 and np.median(trans) <= 0.01, (rot, trans)
    assert rot.max() < 0.15 and trans.max() < 0.01, (rot, trans)


@pytest.mark.e2e
def test_the_joint_graph_beats_the_papers_pipeline(long_results, long_baseline):
    """Issue 7 asks the joint graph to be more accurate than the paper's pipeline run as a baseline.
    The error both share is in the event edge pixels (RESULTS, "Where the error of X comes from"); the
    joint graph also estimates the part of it towards each edge's dark side (``estimate_dark_side``,
    on by default where the lag-only solution is ``ok``), which the paper's pipeline cannot model.
    Measured on these 3 s + 4 s recordings: median 0.058 deg / 0.29 cm against 0.075 / 0.54 (1c21581);
    with the lag alone the two were level (0.071 / 0.49 against 0.075 / 0.54)."""
    rot, trans = _errors(long_results)
    base_rot, base_trans = _errors(long_baseline)
    assert np.median(rot) < np.median(base_rot) and np.median(trans) < np.median(base_trans), \
        (rot, trans, base_rot, base_trans)


@pytest.mark.e2e
def test_accuracy_on_the_short_recordings(seed_results):
    """The 1 s + 1.5 s recordings (fewer windows, a sparser edge cloud) meet the target with less
    margin: measured median 0.094 deg / 0.86 cm over seeds 0-3 (1c21581, the dark-side offset on; lag only
    0.125 / 0.88); over these four (seeds 0-1) 0.092 deg / 0.62 cm, worst 0.211 deg (office seed 0)
    and 0.99 cm (office seed 1)."""
    rot, trans = _errors(seed_results)
    assert all(doc["status"] == "ok" for _, _, doc, _ in seed_results), [d["status"] for *_, d, _ in seed_results]
    assert np.median(rot) < 0.15 and np.median(trans) < 0.01, (rot, trans)
    assert rot.max() < 0.35 and trans.max() < 0.015, (rot, trans)


def _nees(results):
    return np.array([float(e @ np.linalg.solve(np.asarray(doc["covariance"]), e)) for _, _, doc, e in results])


@pytest.mark.e2e
def test_covariance_is_honest_over_seeds(seed_results, held_out_results):
    """Mean NEES of X over the seeds within the band the issue asks for ([3, 12]; chi2(6): 6),
    over 8 recordings of which 4 (seeds 2-3) were held out of fitting the covariance's constants.
    Measured on 4e3cd9a-era code (RESULTS, "Final wall time and robustness"): all 8 mean 5.5, median 3.9
    (when the constants were fitted: 8.6, median 4.1, lab seed 2 the largest at 31.7); with the dark-side
    offset on (1c21581; RESULTS, "Dark-side offset on by default?"): mean 4.6, median 3.3, the ok ones
    within 2.2 sigma per axis (lab seed 2, ill_conditioned lag-only, gets no offset)."""
    fitted, held = _nees(seed_results), _nees(held_out_results)
    nees = np.concatenate([fitted, held])
    assert 3.0 <= np.mean(nees) <= 12.0, (fitted, held)
    # not carried by one recording: the median is in chi2(6)'s central band too (its median 5.3)
    assert 1.5 <= np.median(nees) <= 10.0, (fitted, held)
    # the held-out seeds say ill_conditioned where their uncertainty exceeds 0.2 deg / 1 cm, and an
    # ok one is within 3 sigma of what it says along every axis
    for scene, seed, doc, e in held_out_results:
        if doc["status"] == "ok":
            sd = np.concatenate([np.radians(doc["std_rotation_deg"]), doc["std_translation_m"]])
            assert np.all(np.abs(e) < 3.0 * sd), (scene, seed, e, sd)


@pytest.mark.e2e
def test_textureless_scene_is_ill_conditioned_along_its_error(textureless):
    """Plain walls and one box: the calibration says ill_conditioned, names the weak
    directions, and the true error lies mostly along them."""
    sim = textureless
    doc = calibrate(sim.recording).document
    assert doc["status"] == "ill_conditioned", doc["status_reason"]
    weak = doc["observability"]["weak_directions"]
    assert weak and all("camera" in w["name"] for w in weak)
    assert "camera" in doc["status_reason"]
    # the error in the tolerance-scaled coordinates the uncertainty rule works in
    obs = doc["observability"]
    D = np.array([np.radians(obs["max_std_rotation_deg"])] * 3 + [obs["max_std_translation_m"]] * 3)
    e = _error(doc, np.asarray(sim.truth.T_lidar_camera)) / D
    V = np.array([w["vector"] for w in weak if w["reason"] == "uncertainty"]).T
    Q, _ = np.linalg.qr(V)
    share = float(np.sum((Q.T @ e) ** 2) / np.sum(e ** 2))
    assert share > 0.6, share
