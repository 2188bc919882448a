"""Issue 6 acceptance: LiDAR localisation (deskew + GICP) on simulator recordings.

Ground truth is the simulator's: ``truth.T_world_lidar_at(t)`` with world = the LiDAR
frame of the static stage (= ``lidar0``), the true extrinsic and the true angular
velocity.  The real path: static interval detected from the data, static cloud, contrast
maximisation per event window (``ContrastMaximizer`` via ``estimate_motion``), a
rotation track from the CMax angular velocities, chained deskew + GICP
(``localise_windows``).  True omega is used only in the isolating test.

Two recordings: the shared ``sim_office`` (office, seed 0) and ``office seed 1`` (same
preset, another scene/extrinsic/trajectory draw).  The model constants of the
information (``map_sigma_m``, ``omega_*_sigma``, ``deskew_*``) were set on seeds 2 and 3,
not on these (see service/registration.py), so the NEES test is a held-out check.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from evlcal.service.cmax import estimate_motion
from evlcal.service.event_window import plan_windows
from evlcal.service.registration import (RegistrationConfig, RotationTrack, StaticMap, deskew, localise_windows,
                                         register_scan, window_points)
from evlcal.service.static_stage import accumulate_static_cloud, find_static_interval

HALF_NS = 50_000_000  # LiDAR half window around each event-window centre (the calibrator's)

pytestmark = pytest.mark.e2e


def _err(T_est, T_true):
    """(deg, m, tangent 6-vector) of T_true^-1 T_est, GTSAM order [rot, trans], right perturbation."""
    d = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(T_true) @ T_est))
    return float(np.degrees(np.linalg.norm(d[:3]))), float(np.linalg.norm(d[3:])), d


class Stage:
    """Everything the motion stage has for one recording (computed once per module)."""

    def __init__(self, sim):
        rec, truth = sim.recording, sim.truth
        self.sim, self.rec, self.truth = sim, rec, truth
        self.static = find_static_interval(rec)
        cloud = accumulate_static_cloud(rec, self.static)
        self.map = StaticMap(cloud.xyz, RegistrationConfig())
        m0, m1 = self.static.t1_ns, int(rec.time_range()[1]) + 1
        plan = plan_windows(rec, m0, m1, spacing_ns=50_000_000)
        motions = [m for m in estimate_motion(rec, plan) if m.converged]
        self.times = np.array([m.t_k for m in motions], np.int64)
        self.track = RotationTrack(self.times, np.array([m.omega for m in motions]))
        self.t_static_end = m0
        self._runs = {}

    def poses(self, X, key):
        if key not in self._runs:
            self._runs[key] = localise_windows(self.rec, self.map, self.times, HALF_NS, self.track, X,
                                               t_static_end=self.t_static_end)
        return self._runs[key]

    def errors(self, poses):
        rows = []
        for p in poses:
            if p.ok:
                rows.append(_err(p.T_lidar0_lidark, self.truth.T_world_lidar_at(int(p.t_k))))
        return rows


@pytest.fixture(scope="module")
def office0(sim_office):
    return Stage(sim_office)


OFFICE1 = dict(scene="office", seed=1, static_s=1.0, motion_s=1.5, lidar="avia")
SIMULATIONS = {"office1": [OFFICE1]}  # pre-simulated (conftest)


@pytest.fixture(scope="module")
def office1(request):
    from evlcal.clients.simulate.cache import cached_simulation

    sim = cached_simulation(request.config.cache.mkdir("evlcal-sim"), **OFFICE1)
    return Stage(sim)


def _perturbed(X, deg, metres, seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=3)
    t = rng.normal(size=3)
    D = gtsam.Pose3(gtsam.Rot3.Expmap(np.radians(deg) * a / np.linalg.norm(a)), metres * t / np.linalg.norm(t))
    return X @ D.matrix()


def test_cmax_path_true_extrinsic_meets_the_issue_bounds(office0):
    """Median per-window LiDAR pose error below 0.1 deg and 1 cm with the true extrinsic."""
    poses = office0.poses(office0.truth.T_lidar_camera, "true")
    rows = office0.errors(poses)
    assert len(rows) >= 0.9 * len(poses) and len(poses) >= 20, [p.reason for p in poses if not p.ok]
    rot = np.median([r[0] for r in rows])
    trans = np.median([r[1] for r in rows])
    assert rot < 0.1 and trans < 0.01, (rot, trans)
    # every window that claims success is within a few sigma of the truth, not just the median
    assert max(r[0] for r in rows) < 0.6 and max(r[1] for r in rows) < 0.03


def test_cmax_path_from_an_extrinsic_3deg_20cm_off(office0):
    """Deskew with an extrinsic 3 deg / 0.2 m off the truth: median error below 0.2 deg / 2 cm."""
    X = _perturbed(office0.truth.T_lidar_camera, 3.0, 0.2, seed=7)
    dX = gtsam.Pose3(np.linalg.inv(office0.truth.T_lidar_camera) @ X)
    assert abs(np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(dX.rotation()))) - 3.0) < 1e-6
    assert abs(np.linalg.norm(dX.translation()) - 0.2) < 1e-9
    poses = office0.poses(X, "off")
    rows = office0.errors(poses)
    assert len(rows) >= 0.8 * len(poses), [p.reason for p in poses if not p.ok]
    rot = np.median([r[0] for r in rows])
    trans = np.median([r[1] for r in rows])
    assert rot < 0.2 and trans < 0.02, (rot, trans)


def test_deskew_reduces_the_registration_residual(office0):
    """Same windows, same start (the true pose), CMax track and true extrinsic: the deskewed
    scans fit the static map better (point-to-plane sigma, RMSE) and give better poses."""
    rec, truth, m = office0.rec, office0.truth, office0.map
    X = truth.T_lidar_camera
    sig = {True: [], False: []}
    err = {True: [], False: []}
    for t_k in office0.times[::2]:
        T_true = truth.T_world_lidar_at(int(t_k))
        pts, _ = window_points(rec, int(t_k), HALF_NS, m.config)
        for on in (True, False):
            xyz = deskew(pts, int(t_k), office0.track, X) if on else pts.xyz.astype(np.float64)
            p = register_scan(m, xyz, T_true, int(t_k))
            sig[on].append(p.diagnostics["plane_sigma_m"])
            err[on].append(_err(p.T_lidar0_lidark, T_true)[1])
    s_on, s_off = np.median(sig[True]), np.median(sig[False])
    assert s_on < 0.8 * s_off, (s_on, s_off)
    assert np.median(err[True]) < 0.5 * np.median(err[False]), (np.median(err[True]), np.median(err[False]))


def test_isolated_true_omega_track(office0):
    """The registration alone: true angular velocity sampled every 20 ms, true extrinsic,
    started at the truth - below the bounds with margin."""
    rec, truth = office0.rec, office0.truth
    t_lo, t_hi = truth.motion_interval_ns
    ts = np.arange(t_lo - 100_000_000, t_hi + 100_000_000, 20_000_000)
    track = RotationTrack(ts, truth.omega_at(ts))
    rows = []
    for t_k in office0.times[::2]:
        T_true = truth.T_world_lidar_at(int(t_k))
        from evlcal.service.registration import localise_window

        p = localise_window(rec, office0.map, int(t_k), HALF_NS, track, truth.T_lidar_camera, T_true)
        assert p.ok, p.reason
        rows.append(_err(p.T_lidar0_lidark, T_true))
    assert np.median([r[0] for r in rows]) < 0.06 and np.median([r[1] for r in rows]) < 0.005


def test_rotation_track_spline_follows_the_true_angular_velocity(office0):
    """The true omega sampled every 50 ms (the window spacing) over the motion: the cubic
    track stays much closer to the true omega between samples than straight segments."""
    truth = office0.truth
    t_lo, t_hi = truth.motion_interval_ns
    ts = np.arange(t_lo + 20_000_000, t_hi, 50_000_000)
    tq = np.arange(ts[0], ts[-1], 1_000_000)
    ref = truth.omega_at(tq)
    e_cub = np.linalg.norm(RotationTrack(ts, truth.omega_at(ts)).omega_at(tq) - ref, axis=1)
    e_lin = np.linalg.norm(RotationTrack(ts, truth.omega_at(ts), interpolation="linear").omega_at(tq) - ref, axis=1)
    assert np.sqrt(np.mean(e_cub ** 2)) < 0.3 * np.sqrt(np.mean(e_lin ** 2))
    assert np.sqrt(np.mean(e_cub ** 2)) < 0.015


def test_information_is_honest_over_two_recordings(office0, office1):
    """Normalised error e^T Info e (6 DoF) averages 6 +/- 2 over the windows of two seeds."""
    nees = []
    for st in (office0, office1):
        for p in st.poses(st.truth.T_lidar_camera, "true"):
            if not p.ok:
                continue
            e = _err(p.T_lidar0_lidark, st.truth.T_world_lidar_at(int(p.t_k)))[2]
            nees.append(float(e @ p.information @ e))
    nees = np.array(nees)
    assert nees.size >= 45
    assert 4.0 <= nees.mean() <= 8.0, (nees.mean(), np.median(nees))
    # and not by a few huge values balancing many tiny ones
    assert 2.0 <= np.median(nees) <= 8.0, np.median(nees)


def test_motion_command_writes_lidar_poses(sim_office_file, sim_office, tmp_path, capsys):
    """``evlcal motion`` with ``--extrinsic`` (the true one): per-window LiDAR poses against
    the truth, a 6x6 symmetric positive-definite information, a success flag."""
    import json

    from evlcal.clients.cli import main

    path, _ = sim_office_file
    truth = sim_office.truth
    xfile = tmp_path / "x.json"
    xfile.write_text(json.dumps({"T_lidar_camera": truth.T_lidar_camera.tolist()}))
    out = tmp_path / "motion.json"
    assert main(["motion", str(path), "--out", str(out), "--extrinsic", str(xfile)]) == 0
    doc = json.loads(out.read_text())
    np.testing.assert_allclose(doc["lidar"]["T_lidar_camera"], truth.T_lidar_camera)
    wins = [w for w in doc["windows"] if w["converged"]]
    assert len(wins) >= 20
    rows = []
    for w in doc["windows"]:
        lid = w["lidar"]
        assert isinstance(lid["ok"], bool)
        if not w["converged"]:
            assert lid["ok"] is False and "T_lidar0_lidark" not in lid
            continue
        assert lid["t_ns"] == w["t_k"]
        if lid["ok"]:
            info = np.array(lid["information"])
            assert info.shape == (6, 6) and np.allclose(info, info.T) and np.all(np.linalg.eigvalsh(info) > 0)
            rows.append(_err(np.array(lid["T_lidar0_lidark"]), truth.T_world_lidar_at(int(w["t_k"]))))
    assert len(rows) >= 0.9 * len(wins)
    assert np.median([r[0] for r in rows]) < 0.1 and np.median([r[1] for r in rows]) < 0.01


def test_motion_command_rejects_a_bad_extrinsic_file(sim_office_file, tmp_path, capsys):
    from evlcal.clients.cli import main

    path, _ = sim_office_file
    bad = tmp_path / "bad.json"
    bad.write_text('{"T_lidar_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]}')
    assert main(["motion", str(path), "--out", str(tmp_path / "m.json"), "--extrinsic", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and "not orthonormal" in err
    missing = tmp_path / "none.json"
    missing.write_text('{"X": 1}')
    assert main(["motion", str(path), "--out", str(tmp_path / "m.json"), "--extrinsic", str(missing)]) == 2
    assert "T_lidar_camera" in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()
