"""The service node over real zenoh sessions on loopback (peer mode, one process), its buffers
and its store.  A checksum engine proves that what was streamed arrived intact and complete."""

from __future__ import annotations

import sys
import threading
import types
import uuid
from pathlib import Path

import numpy as np
import pytest

from evlcal.clients.replay import replay
from evlcal.clients.sdk import Rig
from evlcal.service.buffers import BufferedRecording, BufferLimits, Rejected, RigBuffer
from evlcal.service.errors import CalibrationError, ServiceError
from evlcal.service.io import wire
from evlcal.service.node import ServiceNode, rig_key_exprs
from evlcal.service.protocol import CALIBRATE_PARAMETERS, dumps
from evlcal.service.recording import EventArray
from evlcal.service.store import Store

from zenoh_helpers import (CAMERA, LIDAR, digest, digest_engine, free_port, make_recording, session_pair,
                           wait_until)

VECTORS = Path(__file__).parent / "wire_vectors"


@pytest.fixture(scope="module")
def _pair():
    port = free_port()
    with session_pair(port) as (srv, cli):
        yield srv, cli, f"tcp/127.0.0.1:{port}"


@pytest.fixture
def sessions(_pair):
    return _pair[:2]


@pytest.fixture
def endpoint(_pair):
    return _pair[2]


@pytest.fixture
def ns():
    return "t" + uuid.uuid4().hex[:10]  # every test has its own key namespace


def _accepted(rig, events=None, scans=None):
    def ok():
        st = rig.status()
        acc = st["buffer"]["accepted"]
        return st if ((events is None or acc["events"] >= events) and (scans is None or acc["scans"] >= scans)) \
            else None
    return ok


def _stream(rec, rig):
    rig.send_camera_info(rec.camera, rec.lidar)
    for pts, stamp in zip(rec.iter_scans(), rec.scan_table.stamp):
        rig.send_scan(pts, stamp=int(stamp), scan_id=int(pts.scan[0]))
    rig.send_events(rec.events())


def test_two_rigs_stream_intact_and_isolated(sessions, ns, tmp_path):
    srv, cli = sessions
    rec_a, rec_b = make_recording(seed=1, seconds=0.6), make_recording(seed=2, seconds=0.4, points_per_scan=500)
    with ServiceNode(srv, namespace=ns, store=tmp_path / "s.sqlite", engine=digest_engine) as node:
        a, b = Rig(cli, "rig-a", namespace=ns, packet_events=20_000), Rig(cli, "rig-b", namespace=ns)
        try:
            a.wait_for_service()
            b.wait_for_service()
            _stream(rec_a, a)
            _stream(rec_b, b)
            st_a = wait_until(_accepted(a, rec_a.event_count, rec_a.scan_count))
            st_b = wait_until(_accepted(b, rec_b.event_count, rec_b.scan_count))
            assert st_a["buffer"]["events"]["count"] == rec_a.event_count == 120_000
            assert st_b["buffer"]["events"]["count"] == rec_b.event_count == 80_000
            assert st_a["buffer"]["scans"]["points"] == rec_a.point_count
            assert st_a["received"]["event_packets"] == 6 and st_a["rejected"] == {}
            assert st_a["buffer"]["camera"] == CAMERA.to_dict()
            # the buffered recordings are the sent ones, column for column
            assert digest(node.rig("rig-a").buffer.snapshot()) == digest(rec_a)
            assert digest(node.rig("rig-b").buffer.snapshot()) == digest(rec_b)
            # and the served calibration sees exactly them, per rig
            res_a = a.calibrate(progress=False, seed=3)
            res_b = b.calibrate(progress=False)
            want_a = {**digest(rec_a), "params": res_a.result["params"]}
            assert res_a.ok and res_a.result == want_a and res_a.result["params"]["seed"] == 3
            assert res_b.result["events"] == rec_b.event_count and res_b.result["xyz"] == digest(rec_b)["xyz"]
            assert [j["job_id"] for j in a.history()] == [res_a.job_id]
            assert [j["job_id"] for j in b.history()] == [res_b.job_id]
            assert a.result().job_id == res_a.job_id and b.result(res_b.job_id).result == res_b.result
            with pytest.raises(ServiceError, match="no job"):
                a.result(res_b.job_id)  # jobs are per rig
        finally:
            a.close()
            b.close()


def test_replay_at_max_speed_arrives_complete(sessions, ns):
    srv, cli = sessions
    rec = make_recording(seed=5, seconds=1.0, rate=300_000)
    with ServiceNode(srv, namespace=ns, engine=digest_engine) as node:
        rig = Rig(cli, "r", namespace=ns)
        try:
            rig.wait_for_service()
            stats = replay(rec, rig, rate=None, progress=False)
            assert stats["events"] == rec.event_count and stats["scans"] == rec.scan_count
            wait_until(_accepted(rig, rec.event_count, rec.scan_count))
            assert digest(node.rig("r").buffer.snapshot()) == digest(rec)
            assert rig.status()["rejected"] == {}
        finally:
            rig.close()


def test_replay_real_time_is_paced(sessions, ns):
    srv, cli = sessions
    rec = make_recording(seed=6, seconds=0.5, rate=20_000)
    with ServiceNode(srv, namespace=ns):
        rig = Rig(cli, "r", namespace=ns)
        try:
            rig.wait_for_service()
            stats = replay(rec, rig, rate=2.0, progress=False)
            assert 0.2 <= stats["wall_s"] < 1.0  # 0.5 s of data at 2x
            wait_until(_accepted(rig, rec.event_count, rec.scan_count))
        finally:
            rig.close()


def test_every_bad_input_is_counted_with_reason_and_accepted_data_kept(sessions, ns):
    srv, cli = sessions
    rec = make_recording(seed=7, seconds=0.2, rate=50_000)
    with ServiceNode(srv, namespace=ns, max_payload=1024 ** 2):
        rig = Rig(cli, "r", namespace=ns)
        try:
            rig.wait_for_service()
            _stream(rec, rig)
            wait_until(_accepted(rig, rec.event_count, rec.scan_count))
            expected: dict[str, int] = {}
            for p in sorted(VECTORS.glob("*.json")):
                reason = __import__("json").loads(p.read_text()).get("error")
                if reason is None:
                    continue
                stream = "lidar" if reason == "nan_coordinates" else "events"
                rig.send_raw(stream, (VECTORS / f"{p.stem}.bin").read_bytes())
                expected[reason] = expected.get(reason, 0) + 1
            t_last = int(rec.events().t[-1])
            rig.send_events(rec.events()[:100])  # starts before what was accepted
            expected["backwards_time"] = 1
            fresh = EventArray([1, 2], [1, 2], [t_last + 10, t_last + 20], [1, -1])
            pkt = wire.encode_events(fresh, 346, 260, seq=10_000)
            rig.send_raw("events", pkt)  # accepted
            rig.send_raw("events", pkt)  # the same packet again
            expected["duplicate"] = 1
            first_scan = next(iter(rec.iter_scans()))
            rig.send_scan(first_scan, stamp=int(rec.scan_table.stamp[0]) - 1, scan_id=99)  # stamp goes back
            expected["backwards_time"] += 1
            later = EventArray([1], [1], [t_last + 30], [1])
            rig.send_raw("events", wire.encode_events(later, 640, 480))  # not the camera's sensor size
            expected["sensor_mismatch"] = 1
            rig.send_raw("lidar", wire.encode_events(later, 346, 260))  # an event packet on the lidar key
            expected["wrong_kind"] = 1
            rig.send_raw("camera_info", b"{not json")
            rig.send_raw("camera_info", dumps({"schema": "evlcal.camera_info/1", "camera": {"width": 3}}))
            expected["bad_camera_info"] = 2
            big = wire.encode_events(make_recording(seed=8, seconds=1.0, rate=200_000).events(), 346, 260)
            assert len(big) > 1024 ** 2 + 64
            rig.send_raw("events", big)  # a real 1.8 MB packet over the 1 MiB limit
            rig.send_raw("camera_info", b" " * (1024 ** 2 + 1))  # camera_info documents are <= 1 MiB
            expected["oversized"] += 2
            st = wait_until(lambda: (lambda s: s if sum(s["rejected"].values()) >= sum(expected.values())
                                     else None)(rig.status()))
            assert st["rejected"] == expected
            reasons = {e["reason"] for e in st["last_errors"]}
            assert reasons <= set(expected) and len(st["last_errors"]) == 20
            assert all(len(e["message"]) > 15 for e in st["last_errors"])
            # the service kept what it accepted (and the one fresh packet) and still works
            assert st["buffer"]["events"]["count"] == rec.event_count + 2
            assert st["buffer"]["scans"]["count"] == rec.scan_count
            assert st["buffer"]["camera"] == CAMERA.to_dict()
        finally:
            rig.close()


def test_queue_overflow_is_counted_not_fatal(sessions, ns):
    srv, cli = sessions
    with ServiceNode(srv, namespace=ns, queue_bytes=1000):
        rig = Rig(cli, "r", namespace=ns)
        try:
            rig.wait_for_service()
            rig.send_camera_info(CAMERA)
            ev = make_recording(seed=9, seconds=0.1, rate=10_000).events()
            rig.send_events(ev)  # one packet of 9 kB > 1000-byte queue
            st = wait_until(lambda: (lambda s: s if s["rejected"] else None)(rig.status()))
            assert st["rejected"] == {"queue_overflow": 1} and st["buffer"]["events"]["count"] == 0
            assert "ingest queue full" in st["last_errors"][0]["message"]
        finally:
            rig.close()


def test_full_queue_holds_the_sender_back_without_loss(sessions, ns):
    srv, cli = sessions
    rec = make_recording(seed=16, seconds=1.0, rate=400_000)
    with ServiceNode(srv, namespace=ns, queue_bytes=250_000, engine=digest_engine) as node:
        rig = Rig(cli, "r", namespace=ns, packet_events=10_000)  # 90 kB packets, room for two
        try:
            rig.wait_for_service()
            _stream(rec, rig)  # 40 event packets sent as fast as zenoh goes
            wait_until(_accepted(rig, rec.event_count, rec.scan_count))
            assert rig.status()["rejected"] == {}
            assert digest(node.rig("r").buffer.snapshot()) == digest(rec)
        finally:
            rig.close()


def test_query_parameters_are_validated(sessions, ns):
    srv, cli = sessions
    with ServiceNode(srv, namespace=ns, engine=digest_engine):
        rig = Rig(cli, "r", namespace=ns)
        rig.wait_for_service()
        with pytest.raises(ServiceError, match="unknown parameter 'max_iter'.*known parameters:.*max_iterations"):
            rig.start_calibration(max_iter=3)
        with pytest.raises(ServiceError, match="parameter 'max_iterations' must be an integer, got 'three'"):
            rig.start_calibration(max_iterations="three")
        with pytest.raises(ServiceError, match="parameter 'window_ms' must be > 0, got -1"):
            rig.start_calibration(window_ms=-1)
        with pytest.raises(ServiceError, match="parameter 'initial' must be 6 numbers"):
            rig.start_calibration(initial=[0, 0, 1])
        with pytest.raises(ServiceError, match="parameter 'limit' must be an integer, got 2.5"):
            rig.query("history", {"limit": 2.5})
        with pytest.raises(ServiceError, match="unknown parameter 'verbose'"):
            rig.query("status", {"verbose": True})
        with pytest.raises(ServiceError, match="has no finished job yet"):
            rig.result()
        # selector parameters are typed the same way
        replies = list(cli.get(f"{ns}/r/history?limit=x", timeout=5))
        assert replies[0].err is not None and b"must be an integer, got 'x'" in replies[0].err.payload.to_bytes()
        st = rig.status()
        assert st["rejected"] == {"bad_query_calibrate": 4, "bad_query_history": 2, "bad_query_status": 1,
                                  "bad_query_result": 1}


def test_default_engine_parameters_are_the_calibrators(sessions, ns):
    srv, cli = sessions
    from evlcal.service import calibrator
    from evlcal.service.protocol import params_from_dataclass

    fields = set(calibrator.CalibrateParams.__dataclass_fields__)
    derived = params_from_dataclass(calibrator.CalibrateParams)
    assert set(derived) == fields and derived["max_windows"].type is int and derived["joint"].type is bool
    assert derived["sigma_px"].type is float and derived["init"].type is list and derived["gates_px"].type is list
    with ServiceNode(srv, namespace=ns) as node:  # the default engine
        spec = node.calibrate_parameters()
        declared = getattr(calibrator, "PARAMETERS", None)
        engine_own = set(declared) if declared is not None else fields
        assert set(spec) == set(CALIBRATE_PARAMETERS) | engine_own  # the common ones and the engine's
        assert spec["max_windows"].type is int
        rig = Rig(cli, "r", namespace=ns)
        rig.wait_for_service()
        with pytest.raises(ServiceError, match="parameter 'max_windows' must be an integer, got 'lots'"):
            rig.start_calibration(max_windows="lots")
        with pytest.raises(ServiceError, match="unknown parameter 'max_window'.*max_windows"):
            rig.start_calibration(max_window=5)
        # accepted parameters (common and the engine's) reach the engine, which fails honestly
        # on an empty buffer
        with pytest.raises(CalibrationError, match="rig 'r' job .*: .+"):
            rig.calibrate(progress=False, max_windows=4, initial=[0, 0, 0, 0.1, 0, 0])
        assert rig.result().envelope["params"] == {"max_windows": 4, "initial": [0, 0, 0, 0.1, 0, 0]}


def test_reset_clears_buffers_and_counters(sessions, ns):
    srv, cli = sessions
    rec = make_recording(seed=10, seconds=0.2, rate=50_000)
    with ServiceNode(srv, namespace=ns):
        rig = Rig(cli, "r", namespace=ns)
        other = Rig(cli, "keep", namespace=ns)
        try:
            rig.wait_for_service()
            other.wait_for_service()
            _stream(rec, rig)
            _stream(rec, other)
            wait_until(_accepted(rig, rec.event_count, rec.scan_count))
            wait_until(_accepted(other, rec.event_count, rec.scan_count))
            rig.send_raw("events", b"junk")
            wait_until(lambda: rig.status()["rejected"])
            out = rig.reset()
            assert out["cleared"] == {"events": rec.event_count, "scans": rec.scan_count}
            st = rig.status()
            assert st["buffer"]["events"]["count"] == 0 and st["buffer"]["scans"]["count"] == 0
            assert st["rejected"] == {} and st["buffer"]["camera"] is None
            assert other.status()["buffer"]["events"]["count"] == rec.event_count  # other rig untouched
            # after a reset the same stream is accepted again (no stale duplicate/time memory)
            _stream(rec, rig)
            wait_until(_accepted(rig, rec.event_count, rec.scan_count))
            assert rig.status()["rejected"] == {}
        finally:
            rig.close()
            other.close()


def test_history_survives_service_restart(sessions, ns, tmp_path):
    srv, cli = sessions
    store = tmp_path / "jobs.sqlite"
    rec = make_recording(seed=11, seconds=0.2, rate=20_000)
    gate = threading.Event()

    def slow_engine(recording, params, progress):
        progress(0.1, "waiting")
        gate.wait(10)
        return {"events": len(recording.events())}

    rig = Rig(cli, "r", namespace=ns)
    try:
        with ServiceNode(srv, namespace=ns, store=store, engine=digest_engine):
            rig.wait_for_service()
            _stream(rec, rig)
            wait_until(_accepted(rig, rec.event_count, rec.scan_count))
            done = rig.calibrate(progress=False)
        with ServiceNode(srv, namespace=ns, store=store, engine=slow_engine) as node:
            rig.wait_for_service()
            hist = rig.history()
            assert [h["job_id"] for h in hist] == [done.job_id]
            assert hist[0]["result"] == done.result and hist[0]["result"]["events"] == rec.event_count
            assert rig.result().result == done.result
            assert rig.status()["buffer"]["events"]["count"] == 0  # buffers are not durable, results are
            started = rig.start_calibration()
            wait_until(lambda: node.store.get(started["job_id"])["state"] == "running")
            with pytest.raises(ServiceError, match="already has job"):
                rig.start_calibration()
        gate.set()  # the node closed with the job running
        with ServiceNode(srv, namespace=ns, store=store, engine=digest_engine):
            rig.wait_for_service()
            hist = rig.history()
            assert [h["job_id"] for h in hist] == [started["job_id"], done.job_id]
            assert hist[0]["state"] == "failed" and "stopped before this job finished" in hist[0]["error"]
            assert rig.result(done.job_id).result == done.result
    finally:
        rig.close()


def test_engine_failures_end_jobs_as_failed(sessions, ns, monkeypatch):
    srv, cli = sessions
    rig = Rig(cli, "r", namespace=ns)

    def broken(recording, params, progress):
        raise ZeroDivisionError("boom")

    with ServiceNode(srv, namespace=ns, engine=broken):
        rig.wait_for_service()
        with pytest.raises(CalibrationError, match="internal error: ZeroDivisionError: boom"):
            rig.calibrate(progress=False)
    with ServiceNode(srv, namespace=ns, engine=lambda r, p, g: {"bad": float("nan")}):
        rig.wait_for_service()
        with pytest.raises(CalibrationError, match="not storable"):
            rig.calibrate(progress=False)
    # the default engine: the estimation issue's module when it exists, an honest failure when not
    monkeypatch.setitem(sys.modules, "evlcal.service.calibrator", None)
    with ServiceNode(srv, namespace=ns):
        rig.wait_for_service()
        with pytest.raises(CalibrationError, match="calibration engine not built yet"):
            rig.calibrate(progress=False)
        assert rig.result().state == "failed"
    fake = types.ModuleType("evlcal.service.calibrator")
    fake.service_engine = lambda recording, params, progress: {"source": recording.source, "n": recording.event_count,
                                                          "sigma": params["sigma_px"]}
    fake.PARAMETERS = {"sigma_px": (float, 1.5, "pixel noise")}  # an engine's own parameter
    monkeypatch.setitem(sys.modules, "evlcal.service.calibrator", fake)
    monkeypatch.setattr(sys.modules["evlcal.service"], "calibrator", fake, raising=False)
    with ServiceNode(srv, namespace=ns):
        rig.wait_for_service()
        assert rig.calibrate(progress=False).result == {"source": "zenoh:r", "n": 0, "sigma": 1.5}
        assert rig.calibrate(progress=False, sigma_px=2).result["sigma"] == 2.0
        with pytest.raises(ServiceError, match="parameter 'sigma_px' must be a number, got 'big'"):
            rig.start_calibration(sigma_px="big")


def test_estimates_reach_watchers_and_the_watch_command(sessions, endpoint, ns, tmp_path, capsys):
    srv, cli = sessions
    from evlcal.clients.cli import main

    with ServiceNode(srv, namespace=ns) as node:
        rig = Rig(cli, "r", namespace=ns)
        rig.wait_for_service()
        with rig.watch(timeout=0.3) as w:
            assert list(w) == []  # nothing fake is published
        got: list = []
        with rig.watch(timeout=5, count=2) as w:
            reader = threading.Thread(target=lambda: got.extend(w))
            reader.start()
            sent = []
            for k in range(200):  # until the subscription is routed and two documents are through
                if len(got) >= 2:
                    break
                d = {"schema": "evlcal.estimate/1", "rig": "r", "t_ns": k, "T_lidar_camera": np.eye(4).tolist()}
                node.publish_estimate("r", d)
                sent.append(d)
                __import__("time").sleep(0.05)
            reader.join(10)
        assert len(got) == 2 and got[0] in sent and got[1] == sent[sent.index(got[0]) + 1]
        with pytest.raises(ServiceError, match="'schema' = 'x'"):
            node.publish_estimate("r", {"schema": "x"})
        # `evlcal watch ID --status` through the shared zenoh options
        cfg = tmp_path / "c.json5"
        cfg.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }')
        assert main(["watch", "r", "--status", "--config", str(cfg), "--connect", endpoint,
                     "--namespace", ns]) == 0
        st = __import__("json").loads(capsys.readouterr().out)
        assert st["schema"] == "evlcal.status/1" and st["rig"] == "r"
        assert st["service"]["instance"] == node.instance


def test_rigs_pattern_splits_rigs_between_instances(sessions, ns):
    srv, cli = sessions
    assert rig_key_exprs("lab-*, car7") == ["lab-$*", "car7"] and rig_key_exprs("*") == ["*"]
    for bad in ("a/b", "x**", " , "):
        with pytest.raises(ServiceError):
            rig_key_exprs(bad)
    ev = make_recording(seed=12, seconds=0.1, rate=10_000).events()
    with ServiceNode(srv, namespace=ns, rigs="lab-*") as lab, ServiceNode(cli, namespace=ns, rigs="car7") as car:
        l1, c7, stray = (Rig(cli, r, namespace=ns, timeout=1.0) for r in ("lab-1", "car7", "boat"))
        try:
            l1.wait_for_service()
            c7.wait_for_service()
            for r in (l1, c7, stray):
                r.send_camera_info(CAMERA)
                r.send_events(ev)
            assert wait_until(_accepted(l1, len(ev)))["service"]["instance"] == lab.instance
            assert wait_until(_accepted(c7, len(ev)))["service"]["instance"] == car.instance
            assert lab.rig_ids() == ["lab-1"] and car.rig_ids() == ["car7"]
            with pytest.raises(ServiceError, match="no evlcal service answered"):
                stray.status()
        finally:
            for r in (l1, c7, stray):
                r.close()


def _chunks(rec, n):
    ev = rec.events()
    return [ev[i:i + n] for i in range(0, len(ev), n)]


def test_buffer_limits_drop_oldest_and_count():
    rec = make_recording(seed=13, seconds=1.0, rate=100_000)
    buf = RigBuffer("r", BufferLimits(max_seconds=0.3))
    for c in _chunks(rec, 10_000):
        buf.add_events(c)
    snap = buf.snapshot()
    t_end = int(rec.events().t[-1])
    kept = snap.events()
    # chunks that ended more than 0.3 s before the newest event are gone, the others kept whole
    chunks = _chunks(rec, 10_000)
    want = [c for c in chunks if int(c.t[-1]) >= t_end - 300_000_000]
    assert 3 <= len(want) < len(chunks) and len(kept) == sum(len(c) for c in want)
    assert kept.t[-1] == t_end and kept.t[0] == want[0].t[0]
    assert buf.dropped["events_age"] + len(kept) == rec.event_count
    assert np.array_equal(kept.t, rec.events().t[rec.event_count - len(kept):])
    by_bytes = RigBuffer("r", BufferLimits(max_bytes=50_000 * 13))
    for c in _chunks(rec, 10_000):
        by_bytes.add_events(c)
    assert by_bytes.nbytes <= 50_000 * 13 and by_bytes.snapshot().event_count == 50_000
    assert by_bytes.dropped == {"events_bytes": rec.event_count - 50_000}
    scans = RigBuffer("r", BufferLimits(max_bytes=3 * 2000 * 28 + 10))  # 28 bytes a point (xyz, refl, t, scan)
    for pts, stamp in zip(rec.iter_scans(), rec.scan_table.stamp):
        scans.add_scan(pts, int(stamp))
    assert scans.snapshot().scan_count == 3
    assert scans.dropped == {"scans_bytes": rec.scan_count - 3, "points_bytes": (rec.scan_count - 3) * 2000}
    with pytest.raises(ServiceError, match="max_seconds"):
        BufferLimits(max_seconds=0)


def test_buffer_rejects_duplicates_and_backwards_time():
    rec = make_recording(seed=14, seconds=0.2, rate=10_000)
    c = _chunks(rec, 500)
    buf = RigBuffer("r")
    buf.add_events(c[0], seq=1)
    buf.add_events(c[1], seq=2)
    with pytest.raises(Rejected) as ei:
        buf.add_events(c[1], seq=2)
    assert ei.value.reason == "duplicate"
    with pytest.raises(Rejected) as ei:
        buf.add_events(c[0], seq=3)
    assert ei.value.reason == "backwards_time" and str(int(c[0].t[0])) in str(ei.value)
    assert buf.snapshot().event_count == 1000


def test_buffered_recording_behaves_like_memory_recording():
    rec = make_recording(seed=15, seconds=0.5, rate=100_000)
    buf = RigBuffer("r")
    buf.set_camera(CAMERA, LIDAR)
    for c in _chunks(rec, 7_777):
        buf.add_events(c)
    for pts, stamp in zip(rec.iter_scans(), rec.scan_table.stamp):
        buf.add_scan(pts, int(stamp))
    snap = buf.snapshot()
    assert isinstance(snap, BufferedRecording) and snap.time_range() == rec.time_range()
    t0, _ = rec.time_range()
    for a, b in [(t0 + 1_234_567, t0 + 98_765_432), (t0, t0 + 1), (None, t0 + 5), (t0 + 400_000_000, None)]:
        x, y = snap.events(a, b), rec.events(a, b)
        assert np.array_equal(x.t, y.t) and np.array_equal(x.x, y.x)
        p, q = snap.points(a, b), rec.points(a, b)
        assert np.array_equal(p.xyz, q.xyz) and np.array_equal(p.scan, q.scan)
    assert [len(e) for e in snap.iter_events(50_000_000)] == [len(e) for e in rec.iter_events(50_000_000)]
    assert all(np.array_equal(a.t, b.t) for a, b in zip(snap.iter_scans(), rec.iter_scans()))
    s0, c0 = snap.event_counts(10_000_000)
    s1, c1 = rec.event_counts(10_000_000)
    assert np.array_equal(s0, s1) and np.array_equal(c0, c1)
    buf.add_events(EventArray([1], [1], [int(rec.events().t[-1]) + 1], [1]))
    assert snap.event_count == rec.event_count  # a snapshot does not grow
    assert buf.snapshot().event_count == rec.event_count + 1


def test_store_round_trip_and_recovery(tmp_path):
    path = tmp_path / "x.sqlite"
    s = Store(path)
    s.create("j1", "r", {"a": 1})
    s.update("j1", state="done", result={"T": [[1, 0], [0, 1]]}, finished=5.0)
    s.create("j2", "r", {})
    s.update("j2", state="running")
    s.close()
    s = Store(path)
    try:
        assert s.recovered == 1
        assert s.get("j1")["result"] == {"T": [[1, 0], [0, 1]]} and s.get("j1")["params"] == {"a": 1}
        assert s.get("j2")["state"] == "failed" and [j["job_id"] for j in s.history("r")] == ["j2", "j1"]
        with pytest.raises(ServiceError, match="unknown job field 'colour'"):
            s.update("j1", colour="red")
    finally:
        s.close()


def test_zenoh_config_files_and_overrides(tmp_path):
    from evlcal.clients.zenoh_config import make_config

    good = tmp_path / "z.json5"
    good.write_text('// comment\n{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] } }\n')
    cfg = make_config(good, listen=["tcp/127.0.0.1:0"])
    assert '"client"' in cfg.get_json("mode") and "7447" in cfg.get_json("connect/endpoints")
    assert "127.0.0.1:0" in cfg.get_json("listen/endpoints")
    assert '"peer"' in make_config(good, mode="peer").get_json("mode")
    with pytest.raises(ServiceError, match="no such file"):
        make_config(tmp_path / "missing.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ServiceError, match="bad.json5"):
        make_config(bad)
    with pytest.raises(ServiceError, match="zenoh mode 'boss'"):
        make_config(None, mode="boss")
