"""Event lag: the alternating estimate recovers a known lag; the flow sign follows the motion."""

from __future__ import annotations

import numpy as np
import pytest

from evlcal.service.association import Association
from evlcal.service.event_lag import flow_signs, update_lag


def _rows(n, lag_true, lag_now, rng, balance=0.0, outliers=0.1):
    s = np.where(rng.uniform(size=n) < 0.5 * (1 + balance), 1.0, -1.0)
    offset = 0.05  # what a slightly wrong extrinsic leaves: the same for both directions
    r = (lag_true - lag_now) * s + offset + rng.normal(0, 0.3, n)
    bad = rng.uniform(size=n) < outliers
    r[bad] = rng.uniform(-3, 3, bad.sum())
    return r, s


@pytest.mark.parametrize("lag_true", [0.0, 0.25, 0.6])
def test_update_lag_recovers_a_known_lag(lag_true):
    rng = np.random.default_rng(3)
    r, s = _rows(4000, lag_true, 0.1, rng)
    est = update_lag(0.1, r, s)
    assert est.applied
    assert est.lag_px == pytest.approx(lag_true, abs=0.03)
    assert est.step_px == pytest.approx(est.lag_px - 0.1)
    # a second step at the new lag has (almost) nothing left to explain
    r2, s2 = _rows(4000, lag_true, est.lag_px, rng)
    assert abs(update_lag(est.lag_px, r2, s2).step_px) < 0.03


def test_update_lag_refuses_one_sided_motion_and_few_rows():
    rng = np.random.default_rng(4)
    r, s = _rows(4000, 0.5, 0.0, rng, balance=0.9)
    est = update_lag(0.0, r, s)
    assert not est.applied and est.lag_px == 0.0 and est.balance > 0.6
    r, s = _rows(50, 0.5, 0.0, rng)
    assert not update_lag(0.0, r, s).applied


def test_update_lag_clips_to_bounds_and_checks_shapes():
    rng = np.random.default_rng(5)
    r, s = _rows(4000, 5.0, 0.0, rng, outliers=0.0)
    assert update_lag(0.0, r, s, bounds_px=(-0.5, 1.5)).lag_px == 1.5
    with pytest.raises(ValueError, match="shape"):
        update_lag(0.0, np.zeros(3), np.zeros(4))


def test_flow_signs_follow_the_rotation():
    """Camera turning about its y axis (omega_y > 0 turns the optical axis towards +x): static points move
    towards -x in the image, so a vertical edge (normal +x) has sign -1, and +1 the other way."""
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    X = np.eye(4)  # camera = LiDAR
    L = np.eye(4)
    pts = np.array([[0.0, 0.0, 3.0], [0.5, 0.2, 2.0], [-0.4, -0.3, 4.0]])
    normals = np.tile([1.0, 0.0], (3, 1))
    a = Association(np.arange(3), np.zeros((3, 2)), normals, np.zeros((3, 2)), np.zeros(3))
    s = flow_signs(a, pts, L, X, np.array([0.0, 1.0, 0.0]), K)
    # independent check: project the points after a small rotation of the camera
    th = 1e-3
    R_wc = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    p_new = pts @ R_wc  # camera-frame coordinates after the camera turned: R_wc^T p
    u0 = pts[:, 0] / pts[:, 2]
    u1 = p_new[:, 0] / p_new[:, 2]
    np.testing.assert_array_equal(s, np.sign(u1 - u0))
    assert np.all(s == -1)
    s_back = flow_signs(a, pts, L, X, np.array([0.0, -1.0, 0.0]), K)
    assert np.all(s_back == 1)
    # flow along the edge (horizontal normal, vertical flow component zero) gives 0
    a_h = Association(np.arange(1), np.zeros((1, 2)), np.array([[0.0, 1.0]]), np.zeros((1, 2)), np.zeros(1))
    assert flow_signs(a_h, pts[:1], L, X, np.array([0.0, 1.0, 0.0]), K)[0] == 0.0


@pytest.mark.e2e
def test_the_calibrator_estimates_the_lag_the_simulator_truth_shows(sim_office):
    """The lag the outer loop estimates agrees with the lag measured from the ground truth
    alone (true rotation warp, true 3D edges: tests/lag_truth.py); without the lag model the
    residuals would carry it (the estimate starts at 0)."""
    from lag_truth import measured_event_lag

    from evlcal.service.calibrator import calibrate

    truth_lag = measured_event_lag(sim_office)
    assert 0.2 < truth_lag < 0.6  # the simulator's events really trail its edges
    doc = calibrate(sim_office.recording).document
    est = doc["diagnostics"]["event_lag_px"]
    assert abs(est - truth_lag) < 0.15, (est, truth_lag)
    lag_rounds = [r["event_lag"] for r in doc["diagnostics"]["rounds"] if "event_lag" in r]
    assert lag_rounds and all(abs(r["balance"]) < 0.6 for r in lag_rounds)
