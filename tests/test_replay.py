"""Replay and the service across processes: a zenoh router process, an ``evlcal serve`` process
and client processes, all on 127.0.0.1 (free ports, multicast off, everything closed in finally)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from evlcal.clients.replay import parse_rate
from evlcal.clients.sdk import Rig
from evlcal.clients.zenoh_config import loopback_config
from evlcal.service.errors import ServiceError
from evlcal.service.io import write_native

from zenoh_helpers import digest, free_port, make_recording, wait_until

TESTS = Path(__file__).parent
PY = sys.executable
EVLCAL = [PY, "-m", "evlcal.clients.cli"]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), env.get("PYTHONPATH", "")])
    return env


class Procs:
    """Started subprocesses, their stderr in files; all stopped in ``close()``."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: list[tuple[subprocess.Popen, Path]] = []

    def start(self, name: str, argv: list[str], ready: str | None = None, timeout: float = 30.0):
        err = self.tmp / f"{name}.stderr"
        out = self.tmp / f"{name}.stdout"
        p = subprocess.Popen(argv, stdout=open(out, "wb"), stderr=open(err, "wb"), env=_env(), cwd=self.tmp)
        self.procs.append((p, err))
        if ready:
            def is_ready():
                if p.poll() is not None:
                    raise AssertionError(f"{name} exited {p.returncode}: {err.read_text()[-2000:]}")
                return ready in err.read_text()
            wait_until(is_ready, timeout)
        return p

    def close(self) -> None:
        for p, _ in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p, _ in reversed(self.procs):
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


def _config(path: Path, mode: str, connect: str) -> Path:
    path.write_text(textwrap.dedent(f"""\
        // zenoh config of a test process: {mode} through the test router, loopback only
        {{
          mode: "{mode}",
          connect: {{ endpoints: ["{connect}"] }},
          scouting: {{ multicast: {{ enabled: false }} }},
        }}
        """))
    return path


STREAMER = r"""
import sys, time, numpy as np
from evlcal.clients.sdk import Rig
from evlcal.clients.zenoh_config import make_config, open_session
from evlcal.service.recording import EventArray
from zenoh_helpers import CAMERA
session = open_session(make_config(sys.argv[1]))
try:
    rig = Rig(session, sys.argv[2])
    rig.wait_for_service(20)
    rig.send_camera_info(CAMERA)
    t = 1_000_000_000
    x = (np.arange(10_000) % 346).astype(np.uint16)
    y = (np.arange(10_000) % 260).astype(np.uint16)
    p = np.ones(10_000, np.int8)
    for k in range(100_000):
        rig.send_events(EventArray(x, y, t + np.arange(10_000) * 100, p))
        t += 1_000_000
        if k == 5:
            print("streaming", file=sys.stderr, flush=True)
        time.sleep(0.002)
finally:
    session.close()
"""


def test_parse_rate():
    assert parse_rate("max") is None and parse_rate("MAX") is None and parse_rate("2.5") == 2.5
    for bad in ("fast", "0", "-1", "nan"):
        with pytest.raises(ServiceError, match="--rate"):
            parse_rate(bad)


def _client_configs(tmp: Path) -> tuple[str, Path, Path]:
    """A free loopback endpoint for the test router, and the service's and the clients' zenoh
    configuration files (client mode, connecting to it)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return (endpoint, _config(tmp / "service.json5", "client", endpoint),
            _config(tmp / "client.json5", "client", endpoint))


def _start_router(procs: "Procs", tmp: Path, endpoint: str):
    return procs.start("router", EVLCAL + ["router", "--listen", endpoint, "--config",
                                           str(_router_config(tmp, endpoint))], ready="ready")


def test_service_and_clients_in_separate_processes_through_a_router(tmp_path):
    rec = make_recording(seed=21, seconds=1.0, rate=300_000)
    write_native(tmp_path / "rec.h5", rec)
    endpoint, svc_cfg, cli_cfg = _client_configs(tmp_path)
    procs = Procs(tmp_path)
    session = None
    try:
        _start_router(procs, tmp_path, endpoint)
        service = procs.start("serve", EVLCAL + ["serve", "--config", str(svc_cfg), "--store",
                                                 str(tmp_path / "svc.sqlite"), "--engine",
                                                 "zenoh_helpers:digest_engine"], ready="ready")
        session = zenoh.open(loopback_config(mode="client", connect=[endpoint]))
        rig = Rig(session, "cam0", timeout=5.0)
        rig.wait_for_service(20)

        # 1. a client process streams and vanishes (SIGKILL) mid-stream: the service carries on
        streamer = procs.start("streamer", [PY, "-c", STREAMER, str(cli_cfg), "dying"], ready="streaming")
        dying = Rig(session, "dying", timeout=5.0)
        wait_until(lambda: dying.status()["buffer"]["accepted"]["events"] >= 100_000, 20)
        streamer.kill()
        streamer.wait(5)
        time.sleep(0.3)
        st = dying.status()
        assert st["rejected"] == {} and st["buffer"]["events"]["count"] % 10_000 == 0  # whole packets only
        n_kept = st["buffer"]["events"]["count"]
        assert n_kept >= 100_000 and dying.status()["buffer"]["events"]["count"] == n_kept
        assert service.poll() is None

        # 2. `evlcal replay` in its own process at max speed: everything arrives, the served
        #    calibration sees exactly the recording (what the offline engine sees on the same file)
        rp = subprocess.run(EVLCAL + ["replay", str(tmp_path / "rec.h5"), "--rig", "cam0", "--rate", "max",
                                      "--quiet", "--config", str(cli_cfg)],
                            capture_output=True, text=True, timeout=60, env=_env())
        assert rp.returncode == 0, rp.stderr
        sent = json.loads(rp.stdout.strip().splitlines()[-1])
        assert sent["events"] == rec.event_count and sent["scans"] == rec.scan_count and sent["accepted"] is True
        wait_until(lambda: rig.status()["buffer"]["accepted"]["events"] >= rec.event_count, 20)
        res = rig.calibrate(progress=False, timeout=30)
        from evlcal.service.io import open_recording

        offline = digest(open_recording(tmp_path / "rec.h5"))
        assert res.result == {**offline, "params": res.result["params"]}
        assert rig.status()["rejected"] == {}

        # 3. the service stops cleanly on SIGTERM and a new process serves the same history
        service.send_signal(signal.SIGTERM)
        assert service.wait(15) == 0
        procs.start("serve2", EVLCAL + ["serve", "--config", str(svc_cfg), "--store", str(tmp_path / "svc.sqlite")],
                    ready="ready")
        rig.wait_for_service(20)
        assert [h["job_id"] for h in rig.history()] == [res.job_id]
        assert rig.result().result == res.result
    finally:
        if session is not None:
            session.close()
        procs.close()


@pytest.mark.e2e
def test_simulator_recording_through_a_router_process_served_equals_offline(tmp_path, sim_office):
    """The simulator recording streamed by an ``evlcal replay`` process through a router process
    to an ``evlcal serve`` process (default engine, online refinement on): the online estimates
    reach a client of the router and move from the nominal towards the truth, and ``evlcal
    calibrate --remote`` (a third process) gets the result ``evlcal calibrate`` computes offline
    on the same file."""
    from evlcal.service.calibrator import nominal_extrinsic

    rec, X_true = sim_office.recording, np.asarray(sim_office.truth.T_lidar_camera)
    write_native(tmp_path / "sim.h5", rec)
    endpoint, svc_cfg, cli_cfg = _client_configs(tmp_path)
    procs = Procs(tmp_path)
    session = None
    try:
        _start_router(procs, tmp_path, endpoint)
        procs.start("serve", EVLCAL + ["serve", "--config", str(svc_cfg), "--store", str(tmp_path / "svc.sqlite")],
                    ready="ready")
        session = zenoh.open(loopback_config(mode="client", connect=[endpoint]))
        rig = Rig(session, "sim", timeout=5.0)
        rig.wait_for_service(20)
        watch = rig.watch(timeout=5.0)
        # at 0.25x real time: at 0.5x the online worker published only one estimate in 7 of 8 runs on
        # 2026-12-14 (f5a0c19's code too: the machine ran slower that day); 3-4 at 0.25x.  Its latency at
        # real time is benchmarks/bench_online.py's business
        rp = subprocess.run(EVLCAL + ["replay", str(tmp_path / "sim.h5"), "--rig", "sim", "--rate", "0.25", "--quiet",
                                      "--config", str(cli_cfg)], capture_output=True, text=True, timeout=120, env=_env())
        assert rp.returncode == 0, rp.stderr
        assert json.loads(rp.stdout.strip().splitlines()[-1])["accepted"] is True
        watch.count = rig.wait_online_idle(timeout=80.0)["published"]
        docs = list(watch)
        assert len(docs) >= 2 and all(d["rig"] == "sim" and d["schema"] == "evlcal.estimate/1" for d in docs)

        def err(T):
            D = np.linalg.inv(X_true) @ np.asarray(T, np.float64)
            return np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))), np.linalg.norm(D[:3, 3])

        (r0, t0), (r1, t1) = err(nominal_extrinsic()), err(docs[-1]["T_lidar_camera"])
        assert r1 < 1.0 < r0 and t1 < t0, ((r0, t0), (r1, t1))
        served = subprocess.run(EVLCAL + ["calibrate", "--remote", "sim", "--out", str(tmp_path / "served.json"),
                                          "--quiet", "--timeout", "300", "--config", str(cli_cfg)],
                                capture_output=True, text=True, timeout=400, env=_env())
        offline = subprocess.run(EVLCAL + ["calibrate", str(tmp_path / "sim.h5"), "--out", str(tmp_path / "off.json"),
                                           "--quiet"], capture_output=True, text=True, timeout=400, env=_env())
        assert served.returncode == offline.returncode, (served.stderr, offline.stderr)
        a = json.loads((tmp_path / "served.json").read_text())
        b = json.loads((tmp_path / "off.json").read_text())
        assert a["status"] == b["status"] and a["windows_used"] == b["windows_used"]
        np.testing.assert_allclose(a["T_lidar_camera"], b["T_lidar_camera"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(a["covariance"], b["covariance"], rtol=1e-6, atol=1e-15)
    finally:
        if session is not None:
            session.close()
        procs.close()


def test_calibrate_via_an_in_process_service_equals_the_offline_engine():
    from evlcal.clients.remote import calibrate_via_service
    from zenoh_helpers import digest_engine

    rec = make_recording(seed=22, seconds=0.5, rate=200_000)
    res, stats = calibrate_via_service(rec, {"seed": 1}, engine=digest_engine, progress=False, timeout=30)
    offline = digest_engine(rec, res.result["params"], lambda f, m: None)
    assert res.ok and res.result == offline and res.result["params"]["seed"] == 1
    assert stats["events"] == rec.event_count == res.result["events"]


QUICK = {"max_windows": 8, "max_rounds": 2, "starts": 1}  # a short run of the real engine


@pytest.mark.e2e
def test_simulated_recording_served_calibration_equals_offline(sim_office):
    """The shared simulator recording through an in-process service: it arrives intact
    (checksums), and the calibration served equals the engine's offline result on the same data."""
    from evlcal.clients.remote import calibrate_via_service
    from evlcal.service.calibrator import calibrate
    from zenoh_helpers import digest_engine

    rec = sim_office.recording
    res, stats = calibrate_via_service(rec, engine=digest_engine, progress=False, timeout=60)
    assert res.result == digest_engine(rec, {}, lambda f, m: None) and stats["events"] == rec.event_count
    from evlcal.service.errors import CalibrationError

    try:
        offline, offline_err = calibrate(rec, dict(QUICK), lambda f, m: None).to_dict(), None
    except CalibrationError as exc:
        offline, offline_err = None, str(exc)
    try:
        served, _ = calibrate_via_service(rec, QUICK, progress=False, timeout=600)  # the default engine
        doc, served_err = served.result, None
    except CalibrationError as exc:
        doc, served_err = None, str(exc)
    if offline_err is not None:  # the engine refuses this data: the service says exactly the same
        assert served_err is not None and served_err.endswith(": " + offline_err), (served_err, offline_err)
        return
    assert served_err is None, served_err
    assert doc["schema"] == "evlcal.result/1" and doc["status"] == offline["status"]
    np.testing.assert_allclose(doc["T_lidar_camera"], offline["T_lidar_camera"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(doc["covariance"], offline["covariance"], rtol=1e-6, atol=1e-15)


def test_cli_reports_bad_input_in_one_line(tmp_path):
    r = subprocess.run(EVLCAL + ["replay", str(tmp_path / "missing.h5"), "--rig", "x", "--rate", "fast"],
                       capture_output=True, text=True, timeout=60, env=_env())
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--rate" in r.stderr and "'fast'" in r.stderr
    r = subprocess.run(EVLCAL + ["serve", "--rigs", "a/b"], capture_output=True, text=True, timeout=60,
                       env=_env(), cwd=tmp_path)
    assert r.returncode == 2 and "--rigs pattern 'a/b'" in r.stderr and r.stderr.count("\n") == 1
    # replay waits for a service and says so in one line when there is none
    rec_path = tmp_path / "r.h5"
    write_native(rec_path, make_recording(seed=23, seconds=0.05, rate=1000))
    cfg = tmp_path / "c.json5"
    cfg.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }')
    r = subprocess.run(EVLCAL + ["replay", str(rec_path), "--rig", "nobody", "--wait", "0.5", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60, env=_env())
    assert r.returncode == 2 and "no evlcal service answered evlcal/nobody/status" in r.stderr
    assert r.stderr.count("\n") == 1


def _router_config(tmp: Path, endpoint: str) -> Path:
    path = tmp / "router.json5"
    path.write_text('{ mode: "router", scouting: { multicast: { enabled: false } } }\n')
    return path
