"""Point-to-edge, hand-eye, between and freeze factors: residuals against constructed truth,
analytic Jacobians against GTSAM's numerical derivatives, row counts, robust weighting."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import (
    numericalDerivative11,
    numericalDerivative21,
    numericalDerivative22,
    numericalDerivative31,
    numericalDerivative32,
    numericalDerivative33,
)

from evlcal.factors import (
    EDGE_OFFSET_KEY,
    X_KEY,
    FactorInputError,
    HandEyeFactor,
    PointToEdgeFactor,
    camera_points,
    freeze_factor,
    hand_eye_residual,
    hand_eye_rotation,
    lidar_key,
    omega_between_measurement,
    point_to_edge_jacobian,
    point_to_edge_residuals,
    reprojection_stats,
    robust_noise,
    rotation_between_factor,
    rotation_key,
)

INTR = (480.0, 470.0, 330.0, 250.0)
KL = lidar_key(3)
KR = rotation_key(3)


def _random_setup(seed: int, n: int = 40):
    """Random X, L, and points placed at known camera coordinates and pixel residuals."""
    rng = np.random.default_rng(seed)
    X = gtsam.Pose3.Expmap(np.r_[rng.normal(size=3), 0.3 * rng.normal(size=3)])
    L = gtsam.Pose3.Expmap(np.r_[0.4 * rng.normal(size=3), rng.normal(size=3)])
    pc = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(1.0, 9.0, n)]
    T = L.compose(X)
    P = np.array([T.transformFrom(p) for p in pc])
    u = np.c_[INTR[0] * pc[:, 0] / pc[:, 2] + INTR[2], INTR[1] * pc[:, 1] / pc[:, 2] + INTR[3]]
    ang = rng.uniform(0, 2 * np.pi, n)
    nrm = np.c_[np.cos(ang), np.sin(ang)]
    d_true = rng.normal(scale=2.0, size=n)
    tang = np.c_[-nrm[:, 1], nrm[:, 0]]
    c = u - d_true[:, None] * nrm + rng.uniform(-5, 5, n)[:, None] * tang
    return X, L, P, c, nrm, d_true, pc


def _values(X, L=None, R=None):
    v = gtsam.Values()
    v.insert(X_KEY, X)
    if L is not None:
        v.insert(KL, L)
    if R is not None:
        v.insert(KR, R)
    return v


def _rel(a, b):
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)


def test_residual_matches_constructed_distance():
    X, L, P, c, n, d_true, pc = _random_setup(0)
    np.testing.assert_allclose(camera_points(L.compose(X), P), pc, atol=1e-9)
    d, valid = point_to_edge_residuals(L.compose(X).matrix(), P, c, n, INTR)
    assert valid.all()
    np.testing.assert_allclose(d, d_true, atol=1e-8)
    # the factor's own numpy residual agrees, and normals are normalised on input
    f = PointToEdgeFactor(X_KEY, KL, P, c, 3.0 * n, INTR)
    np.testing.assert_allclose(f.residuals(X, L)[0], d_true, atol=1e-8)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_point_to_edge_jacobians_match_numerical(seed):
    X, L, P, c, n, _, _ = _random_setup(seed)
    f = PointToEdgeFactor(X_KEY, KL, P, c, n, INTR)
    H = [None, None]
    f._evaluate(f.factor, _values(X, L), H)
    hx_num = numericalDerivative21(lambda x, l: f.residuals(x, l)[0], X, L, 1e-6)
    hl_num = numericalDerivative22(lambda x, l: f.residuals(x, l)[0], X, L, 1e-6)
    assert H[0].shape == (len(P), 6) and H[1].shape == (len(P), 6)
    assert _rel(H[0], hx_num) < 1e-6
    assert _rel(H[1], hl_num) < 1e-6
    # the numpy Jacobian wrt T = L X equals the X Jacobian (right perturbation carries over)
    _, JT, _ = point_to_edge_jacobian(L.compose(X), P, c, n, INTR)
    np.testing.assert_allclose(JT, H[0], atol=1e-12)


def test_linearized_factor_has_n_rows_per_key():
    X, L, P, c, n, _, _ = _random_setup(4, n=25)
    f = PointToEdgeFactor(X_KEY, KL, P, c, n, INTR, loss="none", sigma_px=2.0)
    lin = f.factor.linearize(_values(X, L))
    A, b = lin.jacobian()
    assert A.shape == (25, 12) and b.shape == (25,)
    # whitened by sigma = 2 px
    H = [None, None]
    d = f._evaluate(f.factor, _values(X, L), H)
    np.testing.assert_allclose(A, np.hstack(H) / 2.0, atol=1e-9)
    np.testing.assert_allclose(b, -d / 2.0, atol=1e-9)
    np.testing.assert_allclose(f.factor.error(_values(X, L)), 0.5 * np.sum((d / 2.0) ** 2), rtol=1e-12)


@pytest.mark.parametrize("with_l", [True, False])
def test_edge_offsets_move_the_centroids_and_their_jacobians_match_numerical(with_l):
    X, L, P, c, n, d_true, pc = _random_setup(6)
    rng = np.random.default_rng(11)
    A = np.c_[rng.choice([-1.0, 1.0], len(P)), rng.choice([-1.0, 0.0, 1.0], len(P))]
    o = np.array([0.37, -0.21])
    # the residual is the distance to the centroid moved by (A o) along the normal
    if with_l:
        f = PointToEdgeFactor(X_KEY, KL, P, c, n, INTR, key_o=EDGE_OFFSET_KEY, offset_design=A)
        moved = PointToEdgeFactor(X_KEY, KL, P, c + (A @ o)[:, None] * n, n, INTR)
        np.testing.assert_allclose(f.residuals(X, L, o)[0], moved.residuals(X, L)[0], atol=1e-9)
        np.testing.assert_allclose(f.residuals(X, L, o)[0], d_true - A @ o, atol=1e-8)
    else:
        f = PointToEdgeFactor(X_KEY, None, P, c, n, INTR, lidar_pose=L, key_o=EDGE_OFFSET_KEY, offset_design=A)
    v = _values(X, L if with_l else None)
    v.insert(EDGE_OFFSET_KEY, o)
    H = [None, None, None] if with_l else [None, None]
    d = f._evaluate(f.factor, v, H)
    np.testing.assert_allclose(d, d_true - A @ o, atol=1e-8)
    if with_l:
        num = numericalDerivative33(lambda x, l, oo: f.residuals(x, l, oo)[0], X, L, o, 1e-6)
    else:
        num = numericalDerivative22(lambda x, oo: f.residuals(x, None, oo)[0], X, o, 1e-6)
    assert H[-1].shape == (len(P), 2)
    assert _rel(H[-1], num) < 1e-6
    lin_A, _ = f.factor.linearize(v).jacobian()
    assert lin_A.shape == (len(P), (12 if with_l else 6) + 2)
    with pytest.raises(FactorInputError, match="offset"):
        f.residuals(X, L)
    # a point behind the camera keeps a zero residual and zero rows for the offsets too
    P2 = P.copy()
    P2[0] = L.compose(X).transformFrom(np.array([0.1, 0.2, -2.0]))
    fb = PointToEdgeFactor(X_KEY, KL, P2, c, n, INTR, key_o=EDGE_OFFSET_KEY, offset_design=A)
    vb = _values(X, L)
    vb.insert(EDGE_OFFSET_KEY, o)
    Hb = [None, None, None]
    db = fb._evaluate(fb.factor, vb, Hb)
    assert db[0] == 0.0 and not np.any(Hb[2][0]) and fb.behind_count == 1
    np.testing.assert_allclose(Hb[2][1:], -A[1:])
    with pytest.raises(FactorInputError, match="offset_design"):
        PointToEdgeFactor(X_KEY, KL, P, c, n, INTR, key_o=EDGE_OFFSET_KEY)
    with pytest.raises(FactorInputError, match="offset_design"):
        PointToEdgeFactor(X_KEY, KL, P, c, n, INTR, key_o=EDGE_OFFSET_KEY, offset_design=A[:-1])


def test_x_only_factor_with_constant_lidar_pose():
    X, L, P, c, n, d_true, _ = _random_setup(5)
    f2 = PointToEdgeFactor(X_KEY, KL, P, c, n, INTR)
    f1 = PointToEdgeFactor(X_KEY, None, P, c, n, INTR, lidar_pose=L.matrix())
    H1, H2 = [None], [None, None]
    d1 = f1._evaluate(f1.factor, _values(X), H1)
    f2._evaluate(f2.factor, _values(X, L), H2)
    np.testing.assert_allclose(d1, d_true, atol=1e-8)
    np.testing.assert_allclose(H1[0], H2[0], atol=1e-12)
    A, _ = f1.factor.linearize(_values(X)).jacobian()
    assert A.shape == (len(P), 6)
    with pytest.raises(FactorInputError, match="lidar_pose"):
        PointToEdgeFactor(X_KEY, None, P, c, n, INTR)


def test_points_behind_camera_give_zero_rows_and_are_counted():
    X, L, P, c, n, d_true, pc = _random_setup(6, n=30)
    T = L.compose(X)
    behind = np.array([2, 7, 11, 20])
    pc2 = pc.copy()
    pc2[behind, 2] = np.array([-1.0, 0.0, 0.01, -5.0])
    P2 = np.array([T.transformFrom(p) for p in pc2])
    f = PointToEdgeFactor(X_KEY, KL, P2, c, n, INTR)
    H = [None, None]
    d = f._evaluate(f.factor, _values(X, L), H)
    assert d.shape == (30,) and H[0].shape == (30, 6) and H[1].shape == (30, 6)
    assert f.behind_count == 4
    assert np.all(d[behind] == 0) and np.all(H[0][behind] == 0) and np.all(H[1][behind] == 0)
    front = np.setdiff1d(np.arange(30), behind)
    np.testing.assert_allclose(d[front], d_true[front], atol=1e-8)
    assert np.all(np.abs(H[0][front]).sum(axis=1) > 0)
    A, _ = f.factor.linearize(_values(X, L)).jacobian()
    assert A.shape == (30, 12)
    _, valid = point_to_edge_residuals(T, P2, c, n, INTR)
    assert np.array_equal(np.flatnonzero(~valid), behind)
    # the rows in front keep their exact Jacobians when others are behind (the callback's masked branch)
    hx_num = numericalDerivative21(lambda x, l: f.residuals(x, l)[0], X, L, 1e-6)
    hl_num = numericalDerivative22(lambda x, l: f.residuals(x, l)[0], X, L, 1e-6)
    assert _rel(H[0][front], hx_num[front]) < 1e-6
    assert _rel(H[1][front], hl_num[front]) < 1e-6


@pytest.mark.parametrize("loss,k", [("cauchy", 1.5), ("huber", 1.345)])
def test_robust_weighting_is_per_row(loss, k):
    X, L, P, c, n, _, _ = _random_setup(7, n=20)
    # small residuals on every row except one gross outlier of 40 px
    d_want = np.full(20, 0.2)
    d_want[5] = 40.0
    T = L.compose(X)
    u = np.array([[INTR[0] * q[0] / q[2] + INTR[2], INTR[1] * q[1] / q[2] + INTR[3]] for q in camera_points(T, P)])
    c = u - d_want[:, None] * n
    sigma = 1.0
    plain = PointToEdgeFactor(X_KEY, KL, P, c, n, INTR, loss="none", sigma_px=sigma)
    robust = PointToEdgeFactor(X_KEY, KL, P, c, n, INTR, loss=loss, robust_k=k, sigma_px=sigma)
    Ap, _ = plain.factor.linearize(_values(X, L)).jacobian()
    Ar, _ = robust.factor.linearize(_values(X, L)).jacobian()
    scale = np.linalg.norm(Ar, axis=1) / np.linalg.norm(Ap, axis=1)
    r = d_want / sigma
    if loss == "cauchy":
        w = 1.0 / (1.0 + (r / k) ** 2)
    else:
        w = np.where(np.abs(r) <= k, 1.0, k / np.abs(r))
    np.testing.assert_allclose(scale, np.sqrt(w), rtol=1e-6)
    assert scale[5] < 0.2
    assert np.all(np.delete(scale, 5) > 0.95)


def test_noise_and_input_errors_name_the_field():
    with pytest.raises(FactorInputError, match="loss"):
        robust_noise(3, 1.0, "tukey")
    with pytest.raises(FactorInputError, match="sigma_px"):
        robust_noise(3, -1.0)
    X, L, P, c, n, _, _ = _random_setup(8, n=5)
    with pytest.raises(FactorInputError, match="normals: row 2"):
        bad = n.copy()
        bad[2] = 0
        point_to_edge_residuals(L.compose(X), P, c, bad, INTR)
    with pytest.raises(FactorInputError, match="centroids"):
        point_to_edge_residuals(L.compose(X), P, c[:3], n, INTR)
    with pytest.raises(FactorInputError, match="intrinsics"):
        point_to_edge_residuals(L.compose(X), P, c, n, (0.0, 1.0, 1.0, 1.0))
    # a 3x3 K is accepted and equals the 4-vector form; skew is refused
    K = np.array([[INTR[0], 0, INTR[2]], [0, INTR[1], INTR[3]], [0, 0, 1.0]])
    np.testing.assert_array_equal(point_to_edge_residuals(L.compose(X), P, c, n, K)[0],
                                  point_to_edge_residuals(L.compose(X), P, c, n, INTR)[0])
    K[0, 1] = 0.5
    with pytest.raises(FactorInputError, match="intrinsics: K must be"):
        point_to_edge_residuals(L.compose(X), P, c, n, K)
    with pytest.raises(FactorInputError, match="at least one point"):
        PointToEdgeFactor(X_KEY, KL, np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), INTR)


def test_reprojection_stats_known_values():
    d1 = np.array([1.0, -2.0, 0.0, 5.0])
    v1 = np.array([True, True, False, True])
    s = reprojection_stats([(d1, v1), (np.array([-3.0]), np.array([True]))])
    assert s.n_points == 4 and s.n_behind == 1
    assert s.ppre_px == pytest.approx((1 + 2 + 5 + 3) / 4)
    assert s.median_px == pytest.approx(2.5)
    assert s.rmse_px == pytest.approx(np.sqrt((1 + 4 + 25 + 9) / 4))


# ---- rotation factors ------------------------------------------------------------------

def _rot_setup(seed):
    rng = np.random.default_rng(seed)
    X = gtsam.Pose3.Expmap(rng.normal(size=6))
    R = gtsam.Rot3.Expmap(0.6 * rng.normal(size=3))
    return rng, X, R


def test_hand_eye_residual_zero_on_consistent_motion():
    rng, X, R = _rot_setup(10)
    RX = X.rotation()
    L = gtsam.Pose3(RX.compose(R).compose(RX.inverse()), rng.normal(size=3))
    np.testing.assert_allclose(hand_eye_residual(X, L, R), 0.0, atol=1e-12)
    # and equals the LiDAR-side rotation error when L is rotated on the right by a known amount
    e = np.array([0.01, -0.02, 0.015])
    Lp = gtsam.Pose3(L.rotation().compose(gtsam.Rot3.Expmap(e)), L.translation())
    np.testing.assert_allclose(hand_eye_residual(X, Lp, R), -e, atol=1e-10)


@pytest.mark.parametrize("seed", [11, 12])
def test_hand_eye_jacobians_match_numerical(seed):
    rng, X, R = _rot_setup(seed)
    L = gtsam.Pose3.Expmap(rng.normal(size=6))  # arbitrary, large residual
    f = HandEyeFactor(X_KEY, KL, KR, sigma_rad=0.01)
    H = [None, None, None]
    e = f._evaluate(f.factor, _values(X, L, R), H)
    np.testing.assert_allclose(e, hand_eye_residual(X, L, R), atol=1e-12)
    h = hand_eye_residual
    for i, nd in enumerate([numericalDerivative31, numericalDerivative32, numericalDerivative33]):
        num = nd(h, X, L, R, 1e-6)
        assert H[i].shape == num.shape
        assert _rel(H[i], num) < 1e-6, i
    A, b = f.factor.linearize(_values(X, L, R)).jacobian()
    assert A.shape == (3, 15)
    # constant-L variant: keys (X, R), same Jacobians
    fc = HandEyeFactor(X_KEY, None, KR, sigma_rad=0.01, lidar_pose=L)
    Hc = [None, None]
    fc._evaluate(fc.factor, _values(X, None, R), Hc)
    np.testing.assert_allclose(Hc[0], H[0], atol=1e-12)
    np.testing.assert_allclose(Hc[1], H[2], atol=1e-12)


def test_omega_between_measurement_and_information():
    w0, w1, dt, s = np.array([0.3, -0.2, 0.5]), np.array([0.5, 0.0, 0.1]), 0.05, 0.02
    meas, info = omega_between_measurement(w0, w1, dt, np.eye(3) / s**2, np.eye(3) / s**2)
    np.testing.assert_allclose(meas.matrix(), gtsam.Rot3.Expmap(np.array([0.4, -0.1, 0.3]) * dt).matrix(), atol=1e-14)
    # Cov(theta) = dt^2 (s^2 + s^2) / 4
    np.testing.assert_allclose(info, np.eye(3) / (dt**2 * s**2 / 2), rtol=1e-12)
    # a between factor is zero at R_{k+1} = R_k Exp(omega dt)
    Rk = gtsam.Rot3.Expmap(np.array([0.1, 0.2, -0.3]))
    f = rotation_between_factor(rotation_key(0), rotation_key(1), meas, info)
    v = gtsam.Values()
    v.insert(rotation_key(0), Rk)
    v.insert(rotation_key(1), Rk.compose(meas))
    assert f.error(v) == pytest.approx(0.0, abs=1e-20)
    with pytest.raises(FactorInputError, match="dt_s"):
        omega_between_measurement(w0, w1, 0.0, np.eye(3), np.eye(3))
    with pytest.raises(FactorInputError, match="information_k1.*positive definite"):
        omega_between_measurement(w0, w1, dt, np.eye(3), -np.eye(3))


def test_hand_eye_rotation_closed_form_recovers_extrinsic():
    rng = np.random.default_rng(13)
    RX = gtsam.Rot3.Expmap(rng.normal(size=3))
    RC = [gtsam.Rot3.Expmap(0.3 * rng.normal(size=3)) for _ in range(8)]
    RL = [RX.compose(r).compose(RX.inverse()).compose(gtsam.Rot3.Expmap(1e-3 * rng.normal(size=3))) for r in RC]
    est = hand_eye_rotation([r.matrix() for r in RL], [r.matrix() for r in RC])
    err = np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(est).between(RX))))
    assert err < 0.5
    # one rotation axis only: the roll about it is undetermined
    ax = np.array([0.0, 0.0, 1.0])
    with pytest.raises(FactorInputError, match="fewer than two axes"):
        hand_eye_rotation([gtsam.Rot3.Expmap(a * RX.matrix() @ ax).matrix() for a in (0.1, 0.2)],
                          [gtsam.Rot3.Expmap(a * ax).matrix() for a in (0.1, 0.2)])


@pytest.mark.parametrize("part", ["translation", "rotation"])
def test_freeze_factor_jacobian_and_zero_at_start(part):
    rng = np.random.default_rng(14)
    X0 = gtsam.Pose3.Expmap(rng.normal(size=6))
    f = freeze_factor(X_KEY, X0, part, 1e-3)
    assert f.error(_values(X0)) == pytest.approx(0.0, abs=1e-20)
    X = X0.retract(0.2 * rng.normal(size=6))

    def h(x):
        if part == "translation":
            return X0.rotation().matrix().T @ (x.translation() - X0.translation())
        return gtsam.Rot3.Logmap(X0.rotation().between(x.rotation()))

    A, b = f.linearize(_values(X)).jacobian()
    num = numericalDerivative11(h, X, 1e-6)
    assert A.shape == (3, 6)
    assert _rel(A * 1e-3, num) < 1e-6
    np.testing.assert_allclose(-b * 1e-3, h(X), atol=1e-12)
