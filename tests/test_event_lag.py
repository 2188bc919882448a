"""Event lag: the flow sign follows the motion; the offsets' regressors and the rule on which of
them the rows can separate from the extrinsic (the graph estimates them: tests/test_graph.py)."""

from __future__ import annotations

import numpy as np
import pytest

from evlcal.service.association import Association, AssociationConfig, EventIndex, associate
from evlcal.service.event_lag import offset_design, separable_offsets

K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])


def test_flow_sign_follows_the_rotation():
    """Camera turning about its y axis (omega_y > 0 turns the optical axis towards +x): static points move
    towards -x in the image, so a vertical edge's rows have ``sign(n . flow) = -sign(n_x)``, and the
    opposite for the opposite turn; no angular velocity, no flow sign."""
    v = np.arange(100.0, 140.0, 0.5)
    px = np.stack([np.full_like(v, 160.0), v], axis=1)  # a vertical edge of event pixels at u = 160
    P = np.array([[0.0, 0.0, 3.0], [0.0, 0.05, 3.0], [0.0, -0.1, 2.0]])  # camera = LiDAR frame; u = 160
    cfg = AssociationConfig(m=10, gate_px=3.0)
    for wy in (1.0, -1.0):
        a = associate(P, None, EventIndex(px), K, 320, 240, np.eye(4), np.eye(4), cfg, omega=np.array([0.0, wy, 0.0]))
        assert len(a) == 3
        # independent check: project the points after a small turn of the camera
        th = 1e-3 * wy
        R_wc = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
        p_new = P[a.index] @ R_wc  # camera-frame coordinates after the turn: R_wc^T p
        du = p_new[:, 0] / p_new[:, 2] - P[a.index, 0] / P[a.index, 2]
        np.testing.assert_array_equal(a.flow_sign, np.sign(a.n[:, 0] * du))
        np.testing.assert_array_equal(a.flow_sign, -np.sign(a.n[:, 0]) * wy)
    assert associate(P, None, EventIndex(px), K, 320, 240, np.eye(4), np.eye(4), cfg).flow_sign is None


def _assoc(s, pol=None):
    n = len(s)
    return Association(np.arange(n), np.zeros((n, 2)), np.tile([1.0, 0.0], (n, 1)), np.zeros((n, 2)), np.zeros(n),
                       polarity=pol, flow_sign=np.asarray(s, np.float64))


def test_offset_design_is_the_flow_sign_and_the_dark_sign():
    a = _assoc([1.0, -1.0, 0.0, 1.0], pol=np.array([0.7, 0.4, -0.9, -0.2]))
    np.testing.assert_array_equal(offset_design(a, dark=False), [[1.0], [-1.0], [0.0], [1.0]])
    np.testing.assert_array_equal(offset_design(a, dark=True), [[1.0, 1.0], [-1.0, -1.0], [0.0, 0.0], [1.0, -1.0]])
    with pytest.raises(ValueError, match="polarity"):
        offset_design(_assoc([1.0]), dark=True)


def test_separable_offsets_need_edges_swept_both_ways_and_enough_rows():
    rng = np.random.default_rng(4)

    def signs(n, balance):
        return np.where(rng.uniform(size=n) < 0.5 * (1 + balance), 1.0, -1.0)

    both = [_assoc(signs(300, 0.0), signs(300, 0.0)) for _ in range(3)]
    cols, rec = separable_offsets(both, dark=True)
    assert cols == ("lag", "dark") and rec["rows"] == 900 and abs(rec["balance"]) < 0.2
    assert separable_offsets(both, dark=False)[0] == ("lag",)
    # one-sided motion: the lag is a shift of all edges (a rotation), so neither is estimated
    one_way = [_assoc(signs(1000, 0.9), signs(1000, 0.0))]
    cols, rec = separable_offsets(one_way, dark=True)
    assert cols is None and rec["balance"] > 0.6
    # dark sides all on one side along n: the lag alone
    s = signs(1000, 0.0)
    cols, rec = separable_offsets([_assoc(s, s * (signs(1000, 0.9)))], dark=True)
    assert cols == ("lag",) and rec["dark_balance"] > 0.6
    # too few rows, no polarity, no flow signs
    assert separable_offsets([_assoc(signs(150, 0.0))], dark=False)[0] is None
    assert separable_offsets([_assoc(signs(500, 0.0))], dark=True)[0] == ("lag",)
    assert separable_offsets([Association(np.arange(2), np.zeros((2, 2)), np.ones((2, 2)), np.zeros((2, 2)),
                                          np.zeros(2))], dark=False)[0] is None


@pytest.mark.e2e
def test_the_calibrator_estimates_the_lag_the_simulator_truth_shows(sim_office):
    """The lag the joint graph estimates agrees with the lag measured from the ground truth
    alone (true rotation warp, true 3D edges: tests/lag_truth.py); without the lag model the
    residuals would carry it (the estimate starts at 0)."""
    from lag_truth import measured_event_lag

    from evlcal.service.calibrator import calibrate

    truth_lag = measured_event_lag(sim_office)
    assert 0.2 < truth_lag < 0.6  # the simulator's events really trail its edges
    doc = calibrate(sim_office.recording).document
    est = doc["diagnostics"]["event_lag_px"]
    assert abs(est - truth_lag) < 0.15, (est, truth_lag)
    switched = [r["offsets_separable"] for r in doc["diagnostics"]["rounds"] if "offsets_separable" in r]
    assert switched and all(abs(r["balance"]) < 0.6 for r in switched)
    assert [r["event_lag"]["in_graph"][0] for r in doc["diagnostics"]["rounds"] if "event_lag" in r][-1] == "lag"
