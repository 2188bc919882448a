"""Robust closed-form hand-eye rotation (factors/rotation.py): one wrong pair among honest ones."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from evlcal.factors.errors import FactorInputError
from evlcal.factors.rotation import hand_eye_rotation, robust_hand_eye_rotation


def _pairs(rng, RX, n, noise_rad):
    RC = [gtsam.Rot3.Expmap(0.3 * rng.normal(size=3)) for _ in range(n)]
    RL = [RX.compose(r).compose(RX.inverse()).compose(gtsam.Rot3.Expmap(noise_rad * rng.normal(size=3))) for r in RC]
    return np.array([r.matrix() for r in RL]), np.array([r.matrix() for r in RC])


def _err_deg(R, RX):
    return float(np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(R).between(RX)))))


def test_one_wrong_pair_is_dropped():
    rng = np.random.default_rng(3)
    RX = gtsam.Rot3.Expmap(rng.normal(size=3))
    RL, RC = _pairs(rng, RX, 5, 2e-3)
    RL[2] = RL[2] @ gtsam.Rot3.Expmap(np.radians(8.0) * np.array([1.0, 0.0, 0.0])).matrix()  # a bad GICP pose
    plain = hand_eye_rotation(RL, RC)
    R, keep = robust_hand_eye_rotation(RL, RC)
    assert list(keep) == [True, True, False, True, True]
    assert _err_deg(R, RX) < 0.3 < _err_deg(plain, RX), (_err_deg(R, RX), _err_deg(plain, RX))


def test_honest_pairs_are_all_kept():
    rng = np.random.default_rng(4)
    RX = gtsam.Rot3.Expmap(rng.normal(size=3))
    RL, RC = _pairs(rng, RX, 8, 2e-3)
    R, keep = robust_hand_eye_rotation(RL, RC)
    assert keep.all() and _err_deg(R, RX) < 0.3
    np.testing.assert_allclose(R, hand_eye_rotation(RL, RC), atol=1e-12)


def test_too_few_axes_still_raises():
    ax = np.array([0.0, 0.0, 1.0])
    with pytest.raises(FactorInputError, match="fewer than two axes"):
        robust_hand_eye_rotation([gtsam.Rot3.Expmap(a * ax).matrix() for a in (0.1, 0.2, 0.3)],
                                 [gtsam.Rot3.Expmap(a * ax).matrix() for a in (0.1, 0.2, 0.3)])
