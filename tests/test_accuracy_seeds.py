"""Issue 7 on several simulated recordings: accuracy over seeds and presets, the honesty of the
covariance (NEES over seeds), and the textureless preset coming out ``ill_conditioned``.

Ground truth: each simulation's ``T_lidar_camera``.  The recordings are the test suite's short
ones (1 s static + 1.5 s motion, Livox Avia); the issue's targets are stated next to what these
short recordings reach (benchmarks/RESULTS.md has the 3 s + 4 s figures).  Slow: e2e."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from evlcal.service.calibrator import calibrate

RUNS = [("office", 0), ("office", 1), ("lab", 0), ("lab", 1)]
# seeds the covariance's constants (service/covariance.py) were not fitted on: they were fitted on
# seeds 0-1 of office and lab, at these lengths and at 3 s + 4 s
HELD_OUT = [("office", 2), ("office", 3), ("lab", 2), ("lab", 3)]


def _simulation(request, scene, seed):
    from conftest import _cache_dir

    from evlcal.clients.simulate.cache import cached_simulation

    return cached_simulation(_cache_dir(request), scene=scene, seed=seed, static_s=1.0, motion_s=1.5, lidar="avia")


def _error(doc, truth):
    """Error of X in its tangent space [rot (rad), trans (m)], right perturbation (the covariance's)."""
    E = np.linalg.inv(truth) @ np.asarray(doc["T_lidar_camera"])
    return np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(E[:3, :3])), E[:3, 3]])


def _results(request, runs):
    out = []
    for scene, seed in runs:
        sim = _simulation(request, scene, seed)
        doc = calibrate(sim.recording).document
        out.append((scene, seed, doc, _error(doc, np.asarray(sim.truth.T_lidar_camera))))
    return out


@pytest.fixture(scope="module")
def seed_results(request):
    return _results(request, RUNS)


@pytest.fixture(scope="module")
def held_out_results(request):
    return _results(request, HELD_OUT)


@pytest.mark.e2e
def test_accuracy_over_seeds_and_presets(seed_results):
    rot = np.array([np.degrees(np.linalg.norm(e[:3])) for *_, e in seed_results])
    trans = np.array([np.linalg.norm(e[3:]) for *_, e in seed_results])
    assert all(doc["status"] == "ok" for _, _, doc, _ in seed_results), [d["status"] for _, _, d, _ in seed_results]
    # issue 7's target is a median of 0.1 deg / 1 cm: met on 3 s + 4 s recordings (benchmarks/
    # bench_accuracy.py: median 0.075 deg / 0.42 cm over these four); on these 1.5 s motion stages
    # we measure a median of 0.11 deg / 0.64 cm (worst: office seed 0, 0.23 deg / 0.9 cm)
    assert np.median(rot) < 0.15 and np.median(trans) < 0.01, (rot, trans)
    assert rot.max() < 0.35 and trans.max() < 0.015, (rot, trans)


def _nees(results):
    return np.array([float(e @ np.linalg.solve(np.asarray(doc["covariance"]), e)) for _, _, doc, e in results])


@pytest.mark.e2e
def test_covariance_is_honest_over_seeds(seed_results, held_out_results):
    """Mean NEES of X over the seeds within the band the issue asks for ([3, 12]; chi2(6): 6),
    over 8 recordings of which 4 (seeds 2-3) were held out of fitting the covariance's constants.
    Measured: fitted seeds 6.7 (1.6-12.3), held out 10.5 (lab seed 2: 31.7, its 1.98 cm error 2.8-3.5 sigma
    along three of the covariance's six eigen-directions; 2.5-5.4 for the other three); all 8: 8.6,
    median 4.1."""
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
def test_textureless_scene_is_ill_conditioned_along_its_error(request):
    """Plain walls and one box: the calibration says ill_conditioned, names the weak
    directions, and the true error lies mostly along them."""
    sim = _simulation(request, "textureless", 0)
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
