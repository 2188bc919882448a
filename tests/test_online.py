"""Online refinement (service/online.py) and its estimates published by the service.

Ground truth: the simulator's T_lidar_camera (``sim_office``).  The replay test runs real
zenoh sessions on 127.0.0.1 (an in-process service, ``clients.remote.loopback_service``)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from evlcal.clients.remote import loopback_service
from evlcal.clients.replay import replay
from evlcal.clients.sdk import Rig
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


@pytest.mark.e2e
def test_replay_publishes_converging_estimates(sim_office):
    """The simulator recording replayed at real time through an in-process service: one
    estimate per integrated window, documents valid, the last within 0.5 deg / 3 cm of the
    truth and closer than the first."""
    rec = sim_office.recording
    X_true = sim_office.truth.T_lidar_camera
    with loopback_service() as (node, cli):
        rig = Rig(cli, "sim")
        try:
            rig.wait_for_service()
            watch = rig.watch(timeout=5.0)
            replay(rec, rig, rate=1.0, progress=False)
            # until the online thread is idle and has published everything it will
            deadline, last, since = time.monotonic() + 80, -1, time.monotonic()
            while time.monotonic() < deadline:
                on = rig.status()["online"]
                if on["published"] != last or on["busy"]:
                    last, since = on["published"], time.monotonic()
                elif time.monotonic() - since > 1.0:
                    break
                time.sleep(0.2)
            watch.count = last
            docs = list(watch)
            st = rig.status()
        finally:
            rig.close()
    assert len(docs) >= 5, st["online"]
    for d in docs:
        _check_document(d)
        assert d["rig"] == "sim"
    # one per integrated window, in order, none lost
    assert [d["windows_integrated"] for d in docs] == list(range(1, len(docs) + 1))
    assert st["online"]["published"] == len(docs) and st["online"]["windows_integrated"] == len(docs)
    assert all(b["t_window_ns"] > a["t_window_ns"] for a, b in zip(docs, docs[1:]))
    r0, t0 = _err(docs[0]["T_lidar_camera"], X_true)
    r1, t1 = _err(docs[-1]["T_lidar_camera"], X_true)
    assert r1 < 0.5 and t1 < 0.03, (r1, t1)
    assert r1 < r0 and t1 < t0, ((r0, t0), (r1, t1))
    assert docs[-1]["status"] == "ok"
    # the covariance shrinks as windows are integrated
    assert np.trace(docs[-1]["covariance"]) < np.trace(docs[0]["covariance"])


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
