"""Online refinement (service/online.py) and its estimates published by the service.

Ground truth: the simulator's T_lidar_camera (``sim_office``).  The replay test runs real
zenoh sessions on 127.0.0.1 (an in-process service, ``clients.remote.loopback_service``)."""

from __future__ import annotations


import numpy as np
import pytest

from evlcal.clients.remote import loopback_service
from evlcal.clients.replay import replay
from evlcal.clients.sdk import Rig
from evlcal.service.calibrator import nominal_extrinsic
from evlcal.service.errors import ServiceError
from evlcal.service.online import ESTIMATE_SCHEMA, OnlineEstimator
from evlcal.service.recording import CroppedRecording

from zenoh_helpers import make_recording, wait_until

STATUSES = {"warming_up", "ok", "ill_conditioned"}


def _err(X, X_true):
    D = np.linalg.inv(np.asarray(X_true)) @ np.asarray(X, np.float64)
    ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return float(ang), float(np.linalg.norm(D[:3, 3]))


def _check_document(doc: dict) -> None:
    assert doc["schema"] == ESTIMATE_SCHEMA
    X = np.asarray(doc["T_lidar_camera"], np.float64)
    assert X.shape == (4, 4) and np.allclose(X[3], [0, 0, 0, 1])
    np.testing.assert_allclose(X[:3, :3] @ X[:3, :3].T, np.eye(3), atol=1e-9)
    C = np.asarray(doc["covariance"], np.float64)
    assert C.shape == (6, 6) and np.allclose(C, C.T, atol=1e-15) and np.all(np.linalg.eigvalsh(C) > 0)
    np.testing.assert_allclose(doc["std_rotation_deg"], np.degrees(np.sqrt(np.diag(C)[:3])), rtol=1e-9)
    np.testing.assert_allclose(doc["std_translation_m"], np.sqrt(np.diag(C)[3:]), rtol=1e-9)
    assert doc["status"] in STATUSES
    assert isinstance(doc["t_ns"], int) and doc["latency_s"] >= 0
    assert doc["ppre_px"] is None or doc["ppre_px"] >= 0


def _nees(doc, X_true) -> float:
    """Squared error of the estimate against the truth under its covariance, in the document's
    tangent: [Log(R_true^T R) rad, R_true^T (t - t_true) m] (right perturbation)."""
    import gtsam

    D = np.linalg.inv(np.asarray(X_true)) @ np.asarray(doc["T_lidar_camera"], np.float64)
    e = np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(D[:3, :3])), D[:3, 3]])
    return float(e @ np.linalg.solve(np.asarray(doc["covariance"]), e))


def test_no_estimate_without_a_static_stage():
    """Data that is moving all the time (random events, LiDAR scans of noise): the estimator
    waits for a static stage, says why, and publishes nothing."""
    rec = make_recording(seed=3, seconds=1.0, rate=50_000)
    est = OnlineEstimator()
    docs = est.step(rec)
    assert docs == [] and est.stage == "waiting_static" and est.integrated == 0
    assert est.error  # the reason is kept for status
    # a step on the same data again does no work and still publishes nothing
    assert est.step(rec) == [] and est.stage == "waiting_static"


def test_static_stage_needs_the_motion_to_have_started(sim_office):
    """Only the static part of the recording buffered: prepared nothing, no estimate."""
    rec = sim_office.recording
    lo, _ = rec.time_range()
    est = OnlineEstimator()
    assert est.step(CroppedRecording(rec, None, lo + int(0.9e9))) == []
    assert est.stage == "waiting_static" and est.graph is None


def test_unknown_online_parameter_is_a_service_error():
    import zenoh

    from evlcal.clients.zenoh_config import loopback_config
    from evlcal.service.node import ServiceNode

    s = zenoh.open(loopback_config())
    try:
        with pytest.raises(ServiceError, match="warmup_window"):
            ServiceNode(s, online_params={"warmup_window": 3})
    finally:
        s.close()


LONG = dict(scene="office", seed=0, static_s=1.0, motion_s=3.0, lidar="avia")
LONG_5S = {**LONG, "motion_s": 5.0}
LAB_34 = dict(scene="lab", seed=0, static_s=3.0, motion_s=4.0, lidar="avia")
SIMULATIONS = {"sim_office_long": [LONG], "sim_office_5s": [LONG_5S], "sim_lab_34": [LAB_34]}  # pre-simulated (conftest)


@pytest.fixture(scope="module")
def sim_office_long(request):
    """The office recording with 3 s of motion (the online estimator integrates one window per
    step, so it needs more motion than ``sim_office`` to publish several estimates)."""
    from evlcal.clients.simulate.cache import cached_simulation

    return cached_simulation(request.config.cache.mkdir("evlcal-sim"), **LONG)


def test_roles_keep_the_newest_window_and_bound_the_work():
    """Integrating: the newest window is localised, the one before it is its deskew support;
    with more new windows than max_track_windows every other older one is left out of the
    track (once a window is localised: the first one starts from the rotation since the static
    stage, which needs them all); warming up: a few targets spread apart."""
    from types import SimpleNamespace

    from evlcal.service.online import _SKIP, _SUPPORT, _TARGET, _TRACK

    est = OnlineEstimator({"max_backlog": 1, "max_track_windows": 5, "warmup_backlog": 3, "warmup_stride": 3})
    est.stage = "integrating"
    assert not np.any(est._roles(12) == _SKIP)  # nothing localised yet: a dense track
    est._next_tk = 10_000_000_000  # centre of the first new window (ns)
    est.states.append(SimpleNamespace(pose=SimpleNamespace(ok=True), t_k=0))
    r = est._roles(12)
    assert r[11] == _TARGET and r[10] == _SUPPORT and np.count_nonzero(r == _TARGET) == 1
    assert list(np.nonzero(r == _TRACK)[0]) == [1, 3, 5, 7, 9]  # 100 ms knots behind the support
    assert list(np.nonzero(r == _SKIP)[0]) == [0, 2, 4, 6, 8]
    assert list(est._roles(3)) == [_TRACK, _SUPPORT, _TARGET]  # few new windows: none left out
    est.stage = "warming_up"
    r = est._roles(12)
    assert list(np.nonzero(r == _TARGET)[0]) == [5, 8, 11] and list(np.nonzero(r == _SUPPORT)[0]) == [4, 7, 10]
    assert list(np.nonzero(r == _SKIP)[0]) == [0, 2]
    # ... and at least warmup_stride windows after the last warm-up window of an earlier step
    est.states[-1].t_k = est._next_tk - 50_000_000  # the window just before the new ones
    assert list(np.nonzero(est._roles(4) == _TARGET)[0]) == [3]
    assert not np.any(est._roles(2) == _TARGET)  # both too close
    est.p.max_backlog = None  # keep all: every window localised
    est.stage = "integrating"
    assert np.all(est._roles(4) == _TARGET)


def test_arrivals_give_the_receipt_of_the_last_needed_packet():
    """The service's latency starts at the packet after which BOTH streams reached t."""
    from evlcal.service.node import _Arrivals

    a = _Arrivals()
    for i in range(10):  # events every 10 ms of data, received at wall 100 + i
        a.record("events", (i + 1) * 10, 100.0 + i)
    a.record("lidar", 50, 103.5)
    a.record("lidar", 100, 109.5)
    assert a.received_at(30) == 103.5  # events reached 30 at 102, LiDAR only at 103.5
    assert a.received_at(60) == 109.5  # LiDAR reached 60 with its second scan
    assert a.received_at(20) == 103.5
    assert a.received_at(101) is None  # neither stream there yet
    a.record("events", 5, 111.0)  # a later packet with older data does not move the maximum back
    assert a.received_at(100) == 109.5
    a.clear()
    assert a.received_at(10) is None


def _step_through(rec, est, step_s: float = 0.2) -> tuple[list, int]:
    """Step ``est`` on ``step_s`` more data at a time (a worker slower than the data) from 0.3 s
    after the static second; checks every document on the way: valid, about the newest window
    whose data is buffered, at most one per step, none while warming up.  Returns the
    documents and the number of warming-up steps."""
    lo, hi = rec.time_range()
    docs, warm_steps = [], 0
    t = lo + int(1.3e9)
    while t <= hi + int(step_s * 1e9):
        c = CroppedRecording(rec, None, min(t, hi + 1))
        out = est.step(c)
        end = est._data_end(c)
        if est.stage == "warming_up":
            warm_steps += 1
            assert out == []
        for d in out:
            _check_document(d)
            # the newest window whose data (t_ns) is buffered: the next one's is not
            assert d["t_ns"] <= end < d["t_ns"] + est.p.window_spacing_ns, (d["t_ns"], end)
        assert len(out) <= 1
        docs += out
        t += int(step_s * 1e9)
    return docs, warm_steps


def test_each_step_integrates_the_newest_complete_window(sim_office):
    """Stepping on 0.2 s more data at a time: every document is about the newest complete
    window of its step, every other window is left out and counted, the warm-up spans steps
    (documents from the step that integrates its windows on).  On this 1.5 s motion only 8
    windows are integrated, too few for an accuracy claim (6 windows started at the truth end
    up to 9 cm off on these recordings: benchmarks/RESULTS.md, 2026-12-25): the estimates must
    not be called ok, and their rotation (from the motion's hand-eye rotation) moves from the
    nominal start towards the truth.  Their translation is not claimed: the warm-up's two
    starts fit its 6 windows about equally (office 0: 0.62 / 0.66 px), and which one wins flips
    with the last bits (GICP's convergence threshold 2e-5 -> 4e-5 rad: 0.6 -> 6.2 cm; office 2
    1.5 -> 8.9 cm).  The accuracy is claimed on 3 s of motion (next test)."""
    rec = sim_office.recording
    X_true = sim_office.truth.T_lidar_camera
    est = OnlineEstimator()
    r_nom, _t_nom = _err(est.X0, X_true)
    docs, warm_steps = _step_through(rec, est)
    assert warm_steps >= 2 and len(docs) >= 2, (warm_steps, len(docs), est.error)
    integ = [h for h in est.history if h["stage"] == "integrating"]
    # the step integrating the warm-up batch holds its estimate back; the next one publishes
    assert integ[0]["docs"] == 0 and integ[1]["docs"] == 1, integ[:2]
    n_windows = (est._next_tk - (est.m0 + est.duration_ns // 2)) // est.p.window_spacing_ns
    assert est.skipped + len(est.states) == n_windows and est.skipped > len(est.states)
    assert docs[-1]["windows_skipped"] == est.skipped
    assert [d["windows_integrated"] for d in docs] == sorted({d["windows_integrated"] for d in docs})
    assert all(d["status"] == "warming_up" and d["status_reason"] for d in docs)
    r1, _t1 = _err(docs[-1]["T_lidar_camera"], X_true)
    assert r1 < r_nom, (r1, r_nom)  # measured 0.25-0.98 deg against 2.56 (seeds 0-3, two GICP thresholds)


def test_stepped_estimates_converge_on_a_longer_motion(sim_office_long):
    """The same stepping on 3 s of motion (16 windows integrated, a rebuild at 10): the
    estimate converges from the nominal start to within 0.5 deg / 3 cm, and no estimate is
    called ok that its own covariance does not cover (chi-square 6 DoF, 99.9 %)."""
    rec = sim_office_long.recording
    X_true = sim_office_long.truth.T_lidar_camera
    est = OnlineEstimator()
    r_nom, t_nom = _err(est.X0, X_true)
    docs, _ = _step_through(rec, est)
    assert len(docs) >= 8 and not est.diag.get("restarts"), (len(docs), est.diag.get("restarts"))
    trail = [(d["windows_integrated"], *np.round(_err(d["T_lidar_camera"], X_true), 4), d["status"],
              round(_nees(d, X_true), 1)) for d in docs]
    r1, t1 = _err(docs[-1]["T_lidar_camera"], X_true)
    assert r1 < 0.5 and t1 < 0.03, trail
    assert r1 < r_nom and t1 < t_nom
    assert all(_nees(d, X_true) <= 22.5 for d in docs if d["status"] == "ok"), trail


@pytest.mark.e2e
def test_replay_publishes_converging_estimates(sim_office_long):
    """The 3 s-motion simulator recording replayed through an in-process service (at 0.12x real
    time, so a loaded test machine still integrates ~20 windows; the latency at real time is
    benchmarks/bench_online.py's business): estimates about ever newer windows, documents
    valid, the service latency consistent with the receipt and publication times, the
    estimate converged from the nominal to within 0.7 deg / 3 cm, every estimate called ``ok``
    covered by its covariance and every other one saying why."""
    rec = sim_office_long.recording
    X_true = sim_office_long.truth.T_lidar_camera
    with loopback_service() as (node, cli):
        rig = Rig(cli, "sim")
        try:
            rig.wait_for_service()
            watch = rig.watch(timeout=5.0)
            replay(rec, rig, rate=0.12, progress=False)
            # until the online thread is idle and has published everything it will
            watch.count = rig.wait_online_idle(timeout=80.0)["published"]
            docs = list(watch)
            st = rig.status()
        finally:
            rig.close()
    assert len(docs) >= 2, (st["online"], list(node.rig("sim").online.history)[-5:])
    for d in docs:
        _check_document(d)
        assert d["rig"] == "sim"
        assert d["received_unix_s"] is not None
        assert d["latency_s"] == pytest.approx(d["published_unix_s"] - d["received_unix_s"], abs=1e-6)
    # ever newer windows, none lost; the windows in between left out and counted
    ints = [d["windows_integrated"] for d in docs]
    assert all(b > a for a, b in zip(ints, ints[1:]))
    assert st["online"]["published"] == len(docs) and st["online"]["windows_integrated"] == ints[-1]
    assert all(b["t_window_ns"] > a["t_window_ns"] for a, b in zip(docs, docs[1:]))
    assert st["online"]["windows_skipped"] == docs[-1]["windows_skipped"] > 0
    assert st["online"]["latency_s"]["n"] == len(docs)
    # the first estimate already holds every warm-up window (integrated at once), so the
    # convergence is measured from the start the service began at (the nominal extrinsic)
    r0, t0 = _err(nominal_extrinsic(), X_true)
    r1, t1 = _err(docs[-1]["T_lidar_camera"], X_true)
    nees = [_nees(d, X_true) for d in docs]
    trail = [(d["windows_integrated"], *np.round(_err(d["T_lidar_camera"], X_true), 4), d["status"], round(e, 1))
             for d, e in zip(docs, nees)]
    # converged from the nominal (2.56 deg / 5.1 cm off), out of the x-rotation / y-translation
    # valley that held 2 of 14 replays under load at 3.8-4.3 cm before the rebuilds; an estimate
    # called ok is covered by its covariance (chi-square 6 DoF, 99.9 %), one that is not says why
    assert r1 < 0.7 < r0 and t1 < 0.03 < t0, (r1, r0, t1, trail)
    assert all(e <= 22.5 for d, e in zip(docs, nees) if d["status"] == "ok"), trail
    assert all(d["status_reason"] for d in docs if d["status"] != "ok"), trail
    # the graph's marginal shrinks as windows are integrated (the reported covariance also holds
    # the spread of the recent estimates, which need not)
    assert np.sum(np.square(docs[-1]["marginal_std"])) < np.sum(np.square(docs[0]["marginal_std"]))


def test_service_reports_the_online_stage_and_reset_restarts_it():
    """Data without a static stage: status says the online estimator waits for one (and why);
    reset gives the rig a new estimator; online=False reports null."""
    rec = make_recording(seed=5, seconds=0.6, rate=20_000)
    with loopback_service() as (node, cli):
        rig = Rig(cli, "r")
        try:
            rig.wait_for_service()
            replay(rec, rig, rate=None, progress=False)
            assert wait_until(lambda: (rig.status()["online"] or {}).get("stage") == "waiting_static"
                              and not rig.status()["online"]["busy"], timeout=20)
            on = rig.status()["online"]
            assert on["published"] == 0 and on["windows_integrated"] == 0 and "static" in on["error"]
            old = node.rig("r").online
            rig.reset()
            replay(rec, rig, rate=None, progress=False)
            assert wait_until(lambda: node.rig("r").online is not old
                              and rig.status()["online"]["stage"] == "waiting_static", timeout=20)
        finally:
            rig.close()
    with loopback_service(online=False) as (node, cli):
        rig = Rig(cli, "r")
        try:
            rig.wait_for_service()
            assert rig.status()["online"] is None
        finally:
            rig.close()


def test_the_valley_probe_steps_back_towards_the_truth(sim_office_long):
    """The x-rotation / y-translation valley: rotating about camera x by a/d moves the image of
    the edges as translating by a along camera y does at their median range d.  On the windows
    of a deterministic run: the truncated fit cost scores the truth better than a point 5 cm
    along the valley; from that point the probe across the valley steps back towards the
    truth; a rebuild never fits worse than the graph it replaces."""
    import gtsam

    rec = sim_office_long.recording
    X_true = np.asarray(sim_office_long.truth.T_lidar_camera)
    lo, hi = rec.time_range()
    est = OnlineEstimator({"sweep_first": None})  # no rebuild while the graph grows
    t = lo + int(1.2e9)
    while est.integrated < 14 and t <= hi:
        est.step(CroppedRecording(rec, None, t))
        t += int(0.1e9)
    assert est.integrated >= 14, est.error
    inside = [w for w in est.states if w.k in est.graph.windows]
    d = float(np.median(np.linalg.norm(est.edges.positions, axis=1)))
    X_v = X_true @ gtsam.Pose3.Expmap(0.05 * np.array([1.0 / d, 0, 0, 0, 1.0, 0])).matrix()

    def err_y(X):  # translation error along camera y (m)
        return float((X_true[:3, :3].T @ (X[:3, 3] - X_true[:3, 3]))[1])

    assert abs(err_y(X_v) - 0.05) < 1e-3 and 0.4 < _err(X_v, X_true)[0] < 1.2
    c_true, c_v = est._fit_costs(inside, [X_true, X_v])
    assert c_true < c_v - 0.05, (c_true, c_v)
    probe = est._probe_valley(inside, X_v)
    assert probe is not None and probe[1] == "y" and probe[2] < 0, probe and probe[1:]
    assert abs(err_y(probe[0])) < 0.03, err_y(probe[0])
    # a graph holding the associations made at the valley point (3 px, not redone; with these
    # windows its solve already leaves the valley), then rebuilt: never a worse fit, and near the truth
    est.p.gates_px, est.p.warmup_final_rounds = (3.0,), 0
    est._start_graph()
    est.integrated = 0
    assert est._integrate_warmup(inside)
    est.integrated = len(inside)
    est.p.gates_px, est.p.warmup_final_rounds = OnlineEstimator().p.gates_px, OnlineEstimator().p.warmup_final_rounds
    est._rebuild(inside)
    rb = est.diag["rebuilds"][-1]
    assert rb["cost_px"][rb["kept"]] == min(rb["cost_px"].values()) and rb["windows"] == len(inside), rb
    assert _err(est.X, X_true)[1] < 0.02, (_err(est.X, X_true), rb)
    assert est.integrated == len(inside) == len(est.graph.windows)


@pytest.fixture(scope="module")
def sim_office_5s(request):
    """The office recording with 5 s of motion: room for a second warm-up."""
    from evlcal.clients.simulate.cache import cached_simulation

    return cached_simulation(request.config.cache.mkdir("evlcal-sim"), **LONG_5S)


def test_a_wrong_warm_up_is_detected_and_done_again(sim_office_5s, monkeypatch):
    """The first hand-eye rotation is forced 6 deg off (as measured once from 3-4 pairs of the
    first second of motion): the new windows then fit the estimate badly or hardly match it
    (inlier fraction, ``OnlineParams.min_inlier_fraction``), the warm-up is dropped within a
    few windows and done again on later windows; no estimate in between is called ok, and
    the estimates of the second warm-up are far closer to the truth."""
    import evlcal.factors.rotation as rotation

    rec = sim_office_5s.recording
    X_true = sim_office_5s.truth.T_lidar_camera
    real = rotation.hand_eye_rotation
    calls = []

    def biased(RL, RC, weights=None):
        R = real(RL, RC, weights)
        calls.append(1)
        if len(calls) == 1:
            c, s_ = np.cos(np.radians(6.0)), np.sin(np.radians(6.0))
            R = R @ np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])  # 6 deg about camera x
        return R

    monkeypatch.setattr(rotation, "hand_eye_rotation", biased)
    est = OnlineEstimator()
    lo, hi = rec.time_range()
    docs, t = [], lo + int(1.2e9)
    restarted_at = None
    while t <= hi + int(0.2e9):
        docs += est.step(CroppedRecording(rec, None, min(t, hi + 1)))
        if restarted_at is None and est.diag.get("restarts"):
            restarted_at = len(docs)
        t += int(0.2e9)
    assert len(calls) >= 2 and restarted_at is not None, (est.diag, est.error)
    before, after = docs[:restarted_at], docs[restarted_at:]
    assert before and all(d["status"] != "ok" for d in before), [d["status"] for d in before]
    # the last estimate of the wrong warm-up already said why: its new windows fit badly, or
    # hardly match at all (a warm-up 0.5-1 m off matches 0-13 points of a window: the PPRE of
    # the windows with 10 matches or more saw only the few that happened to fit)
    f, ppre = before[-1]["inlier_fraction_predictive"], before[-1]["ppre_predictive_px"]
    assert (f is not None and f < est.p.min_inlier_fraction) or (ppre or 0) > est.p.doubt_predictive_ppre_px, \
        (f, ppre, before[-1]["status_reason"])
    assert est.diag["restarts"][0]["windows_integrated"] <= 12, est.diag["restarts"]  # found within 6 new windows
    r_b, t_b = _err(before[-1]["T_lidar_camera"], X_true)
    assert r_b > 2.0 and t_b > 0.1, (r_b, t_b)  # the wrong warm-up really was wrong
    assert after, est.error
    r1, t1 = _err(after[-1]["T_lidar_camera"], X_true)
    assert r1 < r_b / 3 and t1 < t_b / 3, ((r_b, t_b), (r1, t1))
    assert after[0]["windows_integrated"] <= est.p.warmup_windows + 1  # a new graph


@pytest.fixture(scope="module")
def sim_lab_34(request):
    """The lab recording, seed 0, 3 s static + 4 s motion (the accuracy tests' length)."""
    from evlcal.clients.simulate.cache import cached_simulation

    return cached_simulation(request.config.cache.mkdir("evlcal-sim"), **LAB_34)


def test_a_rebuild_keeps_no_worse_an_estimate(sim_lab_34):
    """Stepped as above, every rebuild keeps an estimate no farther from the truth than the
    graph it replaces, the first one here has centimetres to choose between, and from it on
    every estimate is within 0.5 deg / 3 cm.  The
    candidates are chosen on windows they were not fitted on (``rebuild_holdout``).  Chosen on
    the windows they were fitted on, the first rebuild here (9 windows) kept the old graph,
    1.5 deg / 6.1 cm off (fit 0.84 px; the rebuilt one, 0.09 deg / 0.14 cm, 0.96 px; the truth
    0.86 px), and the estimate stayed 1.7-1.9 deg / 6.3-7.4 cm off until the next rebuild at 15
    windows.  Measured with the held-out choice (2026-12-25): at 9 windows 1.55 deg / 6.1 cm
    -> 0.09 / 0.14 (held-out fit 0.76 px against the old graph's 0.96, the truth's 0.70); at 15
    the old graph kept (0.06 deg / 0.4 cm; the rebuilt one 1.9 deg / 6.7 cm)."""
    rec = sim_lab_34.recording
    X_true = np.asarray(sim_lab_34.truth.T_lidar_camera)
    est = OnlineEstimator()
    before, after = [], []
    rebuild = est._rebuild

    def logged(inside):  # the estimate each rebuild starts from and the one it keeps
        before.append(_err(est.X, X_true))
        rebuild(inside)
        after.append(_err(est.X, X_true))

    est._rebuild = logged
    docs, _ = _step_through(rec, est)
    rbs = est.diag.get("rebuilds", [])
    trail = [(rb["windows"], rb["kept"], np.round(b, 3), np.round(a, 3)) for rb, b, a in zip(rbs, before, after)]
    assert len(rbs) == len(before) >= 2, trail
    # a real choice: candidates centimetres apart (measured: ~6 cm at both rebuilds)
    assert max(max(rb["candidates_m"].values()) for rb in rbs) > 0.01, [rb["candidates_m"] for rb in rbs]
    # no rebuild moves the estimate away from the truth by more than the accuracy floor (0.05 deg /
    # 3 mm; measured: 1.55 deg / 6.1 cm -> 0.09 / 0.14 at the first, the old graph kept at the second)
    for (r0, t0), (r1, t1) in zip(before, after):
        assert r1 <= r0 + 0.05 and t1 <= t0 + 0.003, trail
    # from the first rebuild on, every estimate near the truth (measured 0.05-0.09 deg / 0.17-0.41 cm;
    # chosen on the fitted windows: 1.7-1.9 deg / 6.3-7.4 cm for windows 10-14)
    late = [(d["windows_integrated"], *np.round(_err(d["T_lidar_camera"], X_true), 4)) for d in docs
            if d["windows_integrated"] > rbs[0]["windows"]]
    assert late and all(r < 0.5 and t < 0.03 for _, r, t in late), (late, trail)
    r, t = _err(docs[-1]["T_lidar_camera"], X_true)
    assert r < 0.2 and t < 0.01, (r, t, trail)  # measured 0.05 deg / 0.41 cm (0.05 / 0.39 before)
