"""Calibration jobs in a child process (service/job_process.py, ServiceNode(job_process=True)).

The engines here are module-level functions (a child process must unpickle them)."""

from __future__ import annotations

import os

import pytest

from evlcal.clients.remote import loopback_service
from evlcal.clients.replay import replay
from evlcal.clients.sdk import Rig
from evlcal.service.errors import CalibrationError, MotionError
from evlcal.service.job_process import run_in_child
from evlcal.service.recording import MemoryRecording

from zenoh_helpers import make_recording, wait_until


def echo_engine(recording, params, progress):
    progress(0.25, "a quarter")
    progress(0.75, "three quarters")
    return {"events": int(recording.event_count), "pid": os.getpid(), "params": dict(params)}


def failing_engine(recording, params, progress):
    raise MotionError("window 3: omega is not finite (nan)")


def dying_engine(recording, params, progress):
    os._exit(3)


def helper_engine(recording, params, progress):
    """Uses the calibration's helper process, as the real engine does; with ``busy`` it leaves
    the helper working and waits to be stopped."""
    import time

    from evlcal.service import parallel

    hs = parallel.helpers(1)
    pids = {"job": os.getpid(), "helper": hs[0].submit(os.getpid).result() if hs else None}
    with open(params["pids_file"], "w") as f:
        f.write(f"{pids['job']} {pids['helper']}")
    if params.get("busy"):
        hs[0].submit(time.sleep, 60)
        time.sleep(60)
    return pids


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is gone for our purpose
        return f.read().split(") ")[-1][0] != "Z"


def test_the_job_has_a_helper_and_leaves_no_process_behind(tmp_path):
    import threading
    import time

    pids_file = str(tmp_path / "pids")
    out = run_in_child(helper_engine, MemoryRecording(), {"pids_file": pids_file}, lambda f, m: None)
    assert out["helper"] is not None and out["helper"] != out["job"]  # the job child could spawn it
    time.sleep(0.3)
    assert not _alive(out["job"]) and not _alive(out["helper"])
    # stopped while its helper is busy: both are gone soon after
    stop = threading.Event()
    threading.Timer(2.0, stop.set).start()
    with pytest.raises(CalibrationError, match="stopped"):
        run_in_child(helper_engine, MemoryRecording(), {"pids_file": pids_file, "busy": True}, lambda f, m: None,
                     stop=stop)
    job, helper = (int(v) for v in open(pids_file).read().split())
    deadline = time.monotonic() + 5.0
    while (_alive(job) or _alive(helper)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(job) and not _alive(helper)


def test_child_runs_the_engine_and_reports_progress_and_result():
    rec = make_recording(seed=1, seconds=0.2, rate=20_000)
    seen = []
    out = run_in_child(echo_engine, rec, {"max_iterations": 2}, lambda f, m: seen.append((f, m)))
    assert out["pid"] != os.getpid()  # another process did the work
    assert out["events"] == rec.event_count and out["params"] == {"max_iterations": 2}
    assert seen == [(0.25, "a quarter"), (0.75, "three quarters")]


def test_child_errors_come_back_as_errors():
    rec = MemoryRecording()
    with pytest.raises(MotionError, match="omega is not finite"):
        run_in_child(failing_engine, rec, {}, lambda f, m: None)
    with pytest.raises(CalibrationError, match="exited|died"):
        run_in_child(dying_engine, rec, {}, lambda f, m: None)


def test_service_runs_jobs_in_a_child_process():
    rec = make_recording(seed=2, seconds=0.3, rate=20_000)
    with loopback_service(engine=echo_engine, job_process=True, online=False) as (node, cli):
        rig = Rig(cli, "jp")
        try:
            rig.wait_for_service()
            replay(rec, rig, rate=None, progress=False)
            # every event buffered (wait_idle alone does not see what zenoh still carries: one
            # run calibrated on 4743 of the 6000 events)
            wait_until(lambda: rig.status()["buffer"]["accepted"]["events"] >= rec.event_count, timeout=20)
            assert node.wait_idle("jp", timeout=20)
            res = rig.calibrate(progress=False, timeout=60)
        finally:
            rig.close()
    assert res.state == "done", res.error
    assert res.result["pid"] != os.getpid() and res.result["events"] == rec.event_count
